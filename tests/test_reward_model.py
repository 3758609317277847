"""The Bradley–Terry preference reward model on synthetic ranked rollouts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lerobot_prefpi.steering.buffers import EpisodeRef
from lerobot_prefpi.steering.reward_model import (
    IterationLabels,
    PreferenceRewardModel,
    RewardModelShape,
    fit_iteration_reward_model,
    load_reward_model,
    pairwise_accuracy,
    ranking_pairs,
    save_reward_model,
    split_held_out,
)
from lerobot_prefpi.steering.settings import RewardModelSettings

DIM = 6


def _iteration(k: int, n: int = 30, shift: float = 0.0, seed: int = 0, held_out: float = 0.25):
    """n episodes of 20-40 frames; the preference is the mean of input 2 (with one frame's noise), every other input
    noise; the ranking orders by that (best first). Two episodes fail: their input 4 sits low."""
    rng = np.random.default_rng(seed + 100 * k)
    frames, value = {}, {}
    for e in range(n):
        x = rng.normal(size=(int(rng.integers(20, 40)), DIM)).astype(np.float32)
        x[:, 2] += rng.normal(scale=1.0) + shift
        if e in (3, 11):
            x[:, 4] -= 3.0
        frames[EpisodeRef(k, e)] = torch.from_numpy(x)
        value[e] = float(x[:, 2].mean())
    order = sorted(value, key=lambda e: -value[e])
    failed = {3, 11}  # they rank below every success, whatever their input 2
    successful = [e for e in range(n) if e not in failed]
    labels = IterationLabels(k, order, successful, split_held_out(list(range(n)), held_out, seed=seed + k))
    return frames, labels


def test_ranking_pairs_put_every_success_above_every_failure():
    pairs = ranking_pairs([3, 0, 2, 1], successful={0, 1}, iteration=5)
    assert pairs[:3] == [(EpisodeRef(5, 0), EpisodeRef(5, 1)), (EpisodeRef(5, 0), EpisodeRef(5, 3)),
                         (EpisodeRef(5, 0), EpisodeRef(5, 2))]
    assert len(pairs) == 6 and (EpisodeRef(5, 1), EpisodeRef(5, 3)) in pairs  # a success above the higher failure
    assert (EpisodeRef(5, 3), EpisodeRef(5, 2)) in pairs  # failures in the ranking's order


def test_held_out_split_is_seeded_and_leaves_pairs_on_both_sides():
    a, b = split_held_out(range(30), 0.25, seed=3), split_held_out(range(30), 0.25, seed=3)
    assert a == b and len(a) == 8 and a != split_held_out(range(30), 0.25, seed=4)
    assert split_held_out(range(3), 0.5, seed=0) == set() and split_held_out(range(30), 0.0, seed=0) == set()


def test_the_model_learns_the_ranking_and_generalises_to_held_out_rollouts():
    frames, labels = _iteration(0)
    settings = RewardModelSettings(steps=300)
    model, report = fit_iteration_reward_model(frames, [labels], settings, seed=0)
    assert report["pairs_held_out"] == 8 * 7 // 2 and report["pairs_fit"] == 22 * 21 // 2
    assert report["fit_accuracy"] > 0.9
    assert report["held_out_accuracy"] > 0.8
    assert report["next_accuracy"] is None and not report["warm_started"]
    assert report["loss_last"] < report["loss_first"]
    # the per-step reward rises with the preferred input and is indifferent to the others
    x = torch.zeros(50, DIM)
    x[:, 2] = torch.linspace(-2, 2, 50)
    assert float(torch.corrcoef(torch.stack([model(x).detach(), x[:, 2]]))[0, 1]) > 0.9


def test_a_ranking_of_noise_gives_chance_on_held_out_pairs():
    frames, labels = _iteration(0, n=40)
    rng = np.random.default_rng(7)
    labels.order = [int(e) for e in rng.permutation(40)]  # the ranking ignores the episodes' content
    _, report = fit_iteration_reward_model(frames, [labels], RewardModelSettings(steps=300), seed=0)
    assert report["fit_accuracy"] > 0.6  # it can fit noise on its own pairs ...
    assert 0.25 < report["held_out_accuracy"] < 0.75  # ... and that does not carry over


def test_warm_start_reports_the_next_policys_accuracy_and_refits_every_iteration(tmp_path):
    frames0, labels0 = _iteration(0)
    frames1, labels1 = _iteration(1, shift=1.0)  # the next policy's rollouts sit higher
    settings = RewardModelSettings(steps=200)
    first, _ = fit_iteration_reward_model(frames0, [labels0], settings, seed=0)
    save_reward_model(first, {"shape": {"input_dim": DIM, "hidden_dim": 64}}, tmp_path)
    loaded = load_reward_model(tmp_path)
    x = torch.randn(10, DIM)
    assert torch.equal(loaded(x), first(x))  # reloadable, the standardisation included
    second, report = fit_iteration_reward_model({**frames0, **frames1}, [labels0, labels1], settings, seed=1,
                                                previous=loaded)
    assert report["warm_started"] and report["iterations"] == [0, 1]
    assert report["next_accuracy"] > 0.8  # iteration 0's model orders iteration 1's rollouts
    assert report["pairs_fit"] == 2 * (22 * 21 // 2)
    assert torch.equal(second.mean, first.mean)  # the warm start keeps its standardisation
    assert not torch.equal(second(x), first(x))
    with pytest.raises(ValueError, match=r"reads 6 inputs per frame, this iteration's rollouts give 3"):
        fit_iteration_reward_model({r: v[:, :3] for r, v in frames1.items()}, [labels1], settings, seed=0,
                                   previous=loaded)


def test_accuracy_counts_ties_half_and_is_nan_without_pairs():
    model = PreferenceRewardModel(RewardModelShape(input_dim=2, hidden_dim=4))
    for p in model.net.parameters():
        torch.nn.init.zeros_(p)
    frames = {EpisodeRef(0, 0): torch.zeros(3, 2), EpisodeRef(0, 1): torch.ones(3, 2)}
    assert pairwise_accuracy(model, frames, [(EpisodeRef(0, 0), EpisodeRef(0, 1))]) == 0.5
    assert np.isnan(pairwise_accuracy(model, frames, []))


def test_missing_model_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError,
                       match=r"no reward model \(reward_model\.json and reward_model\.safetensors\)"):
        load_reward_model(tmp_path)


@pytest.mark.parametrize("kwargs, match", [
    ({"fit": "yes"}, r"`reward_model\.fit` must be true or false, got 'yes'"),
    ({"steps": 0}, r"`reward_model\.steps` must be an integer >= 1, got 0"),
    ({"hidden_dim": 2.5}, r"`reward_model\.hidden_dim` must be an integer >= 1, got 2\.5"),
    ({"lr": 0}, r"`reward_model\.lr` must be a finite number > 0, got 0"),
    ({"weight_decay": -1.0}, r"`reward_model\.weight_decay` must be a finite number >= 0, got -1\.0"),
    ({"held_out": 1.0}, r"`reward_model\.held_out` must be a share in \[0, 1\), got 1\.0"),
])
def test_bad_settings_name_the_field(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RewardModelSettings(**kwargs)
