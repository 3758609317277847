"""The driver's options around the fine-tune: post-success frames in rollouts, the per-episode mix,
the widened action bounds, the fine-tune's item cache."""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

from helpers import tiny_dataset
from lerobot_prefpi.steering.action_range import normalized_actions, widened_bounds
from lerobot_prefpi.steering.buffers import BranchMixSampler, Draw, EpisodeRef
from lerobot_prefpi.steering.rollout import load_episode, rollout_episodes
from lerobot_prefpi.steering.targets import GymTarget
from lerobot_prefpi.steering.train import BranchedEpisodes


class SucceedsAt(gym.Env):
    """Success is reported from step ``at`` on (never terminates on it); ``fail_after`` ends the
    episode with a failure that many steps after the success."""

    metadata = {"render_fps": 10}

    def __init__(self, at=3, fail_after=None):
        self.at, self.fail_after = at, fail_after
        self.observation_space = spaces.Dict({"agent_pos": spaces.Box(-10, 10, (1,), np.float32)})
        self.action_space = spaces.Box(-1, 1, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return {"agent_pos": np.zeros(1, np.float32)}, {}

    def step(self, action):
        self.t += 1
        success = self.t >= self.at
        failed = self.fail_after is not None and self.t >= self.at + self.fail_after
        info = {"is_success": success and not failed, "height": float(self.t)}
        return {"agent_pos": np.full(1, self.t, np.float32)}, 0.0, failed, False, info


def _metrics(infos):
    return {"max_height": max(i.get("height", 0.0) for i in infos), "steps": float(len(infos) - 1)}


def _act(obs):
    return np.zeros((obs["agent_pos"].shape[0], 1), np.float32)


@pytest.mark.parametrize("post", [0, 2, 50])
def test_post_success_frames_recorded_and_success_judged_at_the_first(tmp_path, post):
    target = GymTarget(SucceedsAt(at=3), metrics_fn=_metrics)
    recs = rollout_episodes([target], _act, 1, tmp_path / f"p{post}", seed=0, max_steps=20, progress=False,
                            post_success_steps=post)
    rec = recs[0]
    assert rec.success is True
    assert rec.length == min(3 + post, 20)  # frames 0..2 lead to success; then `post` more, within max_steps
    assert rec.frames["observation.state"][-1, 0] == rec.length - 1
    assert rec.metrics == {"max_height": 3.0, "steps": 3.0}  # judged at the first success
    assert load_episode(tmp_path / f"p{post}", 0).length == rec.length


def test_post_success_window_ends_early_when_the_target_ends_it(tmp_path):
    target = GymTarget(SucceedsAt(at=2, fail_after=1), metrics_fn=_metrics)
    rec = rollout_episodes([target], _act, 1, tmp_path, seed=0, max_steps=20, progress=False,
                           post_success_steps=10)[0]
    assert rec.length == 3 and rec.success is True and rec.metrics["steps"] == 2.0
    with pytest.raises(ValueError, match="post_success_steps"):
        rollout_episodes([target], _act, 1, tmp_path / "x", seed=0, max_steps=5, post_success_steps=-1)


def _noisy_act(obs):  # a stochastic policy: its samples come from torch's global generator
    return torch.randn(obs["agent_pos"].shape[0], 1).numpy()


def test_rollouts_draw_the_same_policy_noise_in_a_new_process_and_on_resume(tmp_path):
    def roll(out, n=5):
        targets = [GymTarget(SucceedsAt(at=4), metrics_fn=_metrics) for _ in range(2)]
        return rollout_episodes(targets, _noisy_act, n, out, seed=7, max_steps=6, progress=False)

    torch.manual_seed(123)
    first = {r.episode: r.frames["action"] for r in roll(tmp_path / "a")}
    torch.manual_seed(456)  # whatever the generator's state before, the episodes are the same
    again = {r.episode: r.frames["action"] for r in roll(tmp_path / "b")}
    assert all(np.array_equal(first[e], again[e]) for e in range(5))
    assert not np.array_equal(first[0], first[2])  # each batch has its own noise
    # a resumed run: episodes 2 and 3 (one whole batch) missing, re-drawn as the unfaulted run drew them
    for e in (2, 3):
        for f in (tmp_path / "b").glob(f"ep_{e:04d}.*"):
            f.unlink()
    resumed = {r.episode: r.frames["action"] for r in roll(tmp_path / "b")}
    assert all(np.array_equal(first[e], resumed[e]) for e in range(5))


def test_driver_turns_the_widowx_terminate_on_success_off(tmp_path):
    from lerobot.envs.configs import EnvConfig

    from lerobot_prefpi.steering.targets import make_targets

    env = EnvConfig.get_choice_class("prefpi_widowx")(obs_type="state", episode_length=20)

    @dataclasses.dataclass
    class Cfg:
        env: object
        post_success_steps: int
        n_envs: int = 1
        robot: object = None

    for post, expected in ((10, False), (0, True)):
        (target,) = make_targets(Cfg(env, post))
        try:
            assert target.env.unwrapped.terminate_on_success is expected
        finally:
            target.close()
    assert env.terminate_on_success is True  # the user's config is not modified


def test_episode_mix_weighs_every_episode():
    uncond = [EpisodeRef(0, i) for i in range(30)]
    cond = uncond[:6]
    lengths = dict.fromkeys(uncond, 10)
    branch = BranchMixSampler(uncond, cond, lengths, ratio=0.4, seed=0)
    episode = BranchMixSampler(uncond, cond, lengths, ratio=0.4, seed=0, mix="episode")
    assert branch.p_uncond == pytest.approx(0.4 / 1.4)
    assert episode.p_uncond == pytest.approx(0.4 * 30 / (0.4 * 30 + 6))
    draws = [d for d, _ in zip(episode, range(20000))]
    assert np.mean([not d.conditioned for d in draws]) == pytest.approx(12 / 18, abs=0.015)
    with pytest.raises(ValueError, match="mix"):
        BranchMixSampler(uncond, cond, lengths, mix="frame")


def test_widened_bounds_cover_what_succeeded_plus_the_margin():
    actions = np.array([[0.5, -1.2, 0.0], [1.3, 0.2, -0.9]])
    np.testing.assert_allclose(widened_bounds(actions, box=1.0, margin=0.1),
                               [[-1.1, 1.4], [-1.3, 1.1], [-1.1, 1.1]])
    assert widened_bounds(actions, box=1.0, margin=0.0)[2] == [-1.0, 1.0]  # never narrower than the box
    with pytest.raises(ValueError, match="action_margin"):
        widened_bounds(actions, box=1.0, margin=-0.1)


def test_normalized_actions_use_the_policys_stats(tmp_path):
    from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
    from lerobot.processor import NormalizerProcessorStep, PolicyProcessorPipeline

    from lerobot_prefpi.steering.rollout import EpisodeRecord, _save_episode

    rollouts = tmp_path / "iter_000" / "rollouts"
    rollouts.mkdir(parents=True)
    for ep, a in enumerate(([[0.0, 1.0], [2.0, 3.0]], [[4.0, 5.0]])):
        _save_episode(rollouts, EpisodeRecord(ep, ep, {"action": np.array(a, np.float32)}, True, {}, {}))
    step = NormalizerProcessorStep(features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
                                   norm_map={FeatureType.ACTION: NormalizationMode.MIN_MAX},
                                   stats={"action": {"min": np.array([0.0, 1.0]), "max": np.array([2.0, 5.0])}})
    pre = PolicyProcessorPipeline(steps=[step])
    got = normalized_actions({0: rollouts}, [EpisodeRef(0, 0), EpisodeRef(0, 1)], pre)
    np.testing.assert_allclose(got, [[-1.0, -1.0], [1.0, 0.0], [3.0, 1.0]], atol=1e-6)


def test_item_cache_returns_the_same_items_with_each_draws_prompt(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    tiny_dataset(tmp_path / "ds", n_episodes=2, episode_len=6, cond_episodes=())
    ds = LeRobotDataset("local/tiny", root=tmp_path / "ds", delta_timestamps={"action": [0.0, 0.1, 0.2]})
    plain = BranchedEpisodes({0: ds}, "[cfg]")
    cached = BranchedEpisodes({0: ds}, "[cfg]", cache_mb=1)
    for cond in (False, True, False):
        draw = Draw(EpisodeRef(0, 1), 2, cond)
        a, b = plain[draw], cached[draw]
        assert a.keys() == b.keys() and a["task"] == b["task"]
        assert b["task"].startswith("[cfg] ") is cond
        for k, v in a.items():
            if isinstance(v, torch.Tensor):
                assert torch.equal(v, b[k])
    assert len(cached._cache) == 1 and not plain._cache
    tight = BranchedEpisodes({0: ds}, "[cfg]", cache_mb=0)
    tight[Draw(EpisodeRef(0, 0), 0, False)]
    assert not tight._cache  # over the budget: read every time


def test_a_served_dataset_gives_the_fine_tune_the_same_items(tmp_path):
    """The fine-tune's iteration datasets served from memory (read in one pass): every draw's item equals the one
    LeRobot's own __getitem__ gives, with each draw's prompt; nothing is cached twice."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_prefpi.memory_dataset import serve_from_memory

    tiny_dataset(tmp_path / "ds", n_episodes=3, episode_len=5, cond_episodes=(1,))
    ds = LeRobotDataset("local/tiny", root=tmp_path / "ds", delta_timestamps={"action": [-0.1, 0.0, 0.1, 0.2]})
    plain, served = BranchedEpisodes({0: ds}, "[cfg]"), BranchedEpisodes({0: serve_from_memory(ds)}, "[cfg]",
                                                                           cache_mb=1)
    assert served.datasets[0].read == "columns"
    for episode in range(3):
        for frame in range(5):
            for cond in (False, True):
                draw = Draw(EpisodeRef(0, episode), frame, cond)
                a, b = plain[draw], served[draw]
                assert a.keys() == b.keys() and a["task"] == b["task"]
                for k, v in a.items():
                    if isinstance(v, torch.Tensor):
                        assert v.dtype == b[k].dtype and torch.equal(v, b[k]), (draw, k)
    assert not served._cache


class SaysSolved(SucceedsAt):
    def step(self, action):
        obs, r, term, trunc, info = super().step(action)
        return obs, r, term, trunc, {"solved": info.pop("is_success"), **info}


def test_gym_success_key_names_the_envs_success_flag(tmp_path):
    target = GymTarget(SaysSolved(at=2), metrics_fn=_metrics, success_key="solved")
    rec = rollout_episodes([target], _act, 1, tmp_path, seed=0, max_steps=10, progress=False,
                           post_success_steps=1)[0]
    assert rec.success is True and rec.length == 3  # success seen through the key; 1 frame past it
    plain = GymTarget(SaysSolved(at=2), metrics_fn=_metrics)
    assert rollout_episodes([plain], _act, 1, tmp_path / "plain", seed=0, max_steps=10,
                            progress=False)[0].success is None  # no is_success: no detector


def test_widowx_rollouts_record_the_side_and_front_views_for_people(tmp_path):
    from lerobot_prefpi.ranking_ui.video import views_in
    from lerobot_prefpi.steering.targets import WidowXSimTarget

    target = WidowXSimTarget(obs_type="state", visualization_height=32, visualization_width=32)
    try:
        rollout_episodes([target], lambda b: np.tile(target.env.unwrapped.arm_ctrl.tolist() + [1.0], (1, 1)).astype(
            np.float32), 1, tmp_path, seed=0, max_steps=3, progress=False, render=True)
    finally:
        target.close()
    views = views_in(tmp_path, 0)
    assert set(views) == {"side", "agentview"}
    with np.load(views["side"][0]) as data:
        assert data["side"].shape == (3, 32, 32, 3)


def test_prefpi_trains_the_unconditional_branch_on_d_acc_and_ifbc_on_d_plus(tmp_path, monkeypatch):
    """prefpi: D_acc in the uncond branch, D+ in the [cfg] one; --uncond_window narrows D_acc (not D+);
    ifbc trains on D+ alone, without the condition."""
    from helpers import features_of, tiny_diffusion_backbone
    from lerobot_prefpi.policy.configuration_prefpi import PrefPIConfig
    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy
    from lerobot_prefpi.steering import methods as methods_mod
    from lerobot_prefpi.steering import train as train_mod
    from lerobot_prefpi.steering.buffers import Buffers
    from lerobot_prefpi.steering.settings import TrainSettings

    rollouts = tiny_dataset(tmp_path / "iter_000", n_episodes=3, episode_len=8, cond_episodes=())
    inp, out = features_of(rollouts)
    policy = PrefPIPolicy(PrefPIConfig(backbone=tiny_diffusion_backbone(), input_features=inp,
                                       output_features=out, device="cpu"))
    seen = {}

    def spy(policy, preprocessor, episodes, uncond, cond, settings, **kw):
        seen["uncond"], seen["cond"] = list(uncond), list(cond)
        seen["tasks"] = {episodes[Draw(r, 0, False)]["task"] for r in uncond}
        return train_mod.TrainResult(steps=0)

    monkeypatch.setattr(methods_mod, "finetune", spy)
    buffers = Buffers(40, 40, accumulated=[EpisodeRef(0, 0), EpisodeRef(0, 2)], preferred=[EpisodeRef(0, 2)])
    cfg = type("Cfg", (), {})()
    cfg.dataset = type("D", (), {"repo_id": "local/tiny"})()
    cfg.train = TrainSettings(steps=1, batch_size=2)
    cfg.uncond_ratio, cfg.mix, cfg.progress, cfg.uncond_window = 0.4, "branch", False, None
    methods_mod.finetune_method("prefpi", policy, None, {0: tmp_path / "iter_000"}, buffers, cfg)
    assert seen["uncond"] == [EpisodeRef(0, 0), EpisodeRef(0, 2)]
    assert seen["cond"] == [EpisodeRef(0, 2)] and all(not t.startswith("[cfg]") for t in seen["tasks"])
    # --uncond_window=1: D_acc's newest iteration only (D+ is untouched)
    tiny_dataset(tmp_path / "iter_001", n_episodes=2, episode_len=8, cond_episodes=(), seed=2)
    later = Buffers(40, 40, accumulated=[EpisodeRef(0, 0), EpisodeRef(0, 2), EpisodeRef(1, 1)],
                    preferred=[EpisodeRef(0, 2), EpisodeRef(1, 1)])
    cfg.uncond_window = 1
    methods_mod.finetune_method("prefpi", policy, None, {0: tmp_path / "iter_000", 1: tmp_path / "iter_001"}, later,
                                cfg)
    assert seen["uncond"] == [EpisodeRef(1, 1)]
    assert seen["cond"] == [EpisodeRef(0, 2), EpisodeRef(1, 1)]
    cfg.uncond_window = None
    methods_mod.finetune_method("ifbc", policy, None, {0: tmp_path / "iter_000"}, buffers, cfg)
    assert seen["uncond"] == [EpisodeRef(0, 2)]


def test_weight_ema_formula_and_bad_decay():
    from lerobot_prefpi.steering.train import WeightEMA

    p = torch.nn.Parameter(torch.tensor([1.0, -2.0]))
    ema = WeightEMA([p], 0.5)
    with torch.no_grad():
        p.copy_(torch.tensor([3.0, 2.0]))
    ema.update()  # 0.5 * [1, -2] + 0.5 * [3, 2]
    with torch.no_grad():
        p.copy_(torch.tensor([5.0, 0.0]))
    ema.update()  # 0.5 * [2, 0] + 0.5 * [5, 0]
    ema.copy_to_params()
    assert torch.allclose(p.detach(), torch.tensor([3.5, 0.0]))
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        WeightEMA([p], 1.0)
    # the same average as torch's own EMA (what the DPO baseline used before)
    from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

    torch.manual_seed(0)
    net = torch.nn.Linear(3, 2)
    theirs = AveragedModel(net, multi_avg_fn=get_ema_multi_avg_fn(0.9), use_buffers=False)
    theirs.update_parameters(net)
    ours = WeightEMA(list(net.parameters()), 0.9)
    for _ in range(5):
        with torch.no_grad():
            for q in net.parameters():
                q.add_(torch.randn_like(q))
        theirs.update_parameters(net)
        ours.update()
    ours.copy_to_params()
    for a, b in zip(net.parameters(), theirs.module.parameters(), strict=True):
        assert torch.allclose(a, b, atol=1e-6)


class _LinearOnState(torch.nn.Module):
    """A stand-in policy for ``finetune``: squared error of a linear map of the state to the action."""

    def __init__(self):
        super().__init__()
        self.config = type("C", (), {"device": "cpu"})()
        self.lin = torch.nn.Linear(4, 2)

    def forward(self, batch):
        return ((self.lin(batch["observation.state"]) - batch["action"]) ** 2).mean(), {}


def test_ema_decay_deploys_the_average_of_the_trained_weights(tmp_path):
    """--train.ema_decay: the fine-tune deploys the EMA, closer to the start than the last step;
    off (0) the last step's weights; a decay outside [0, 1) is refused naming the field."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_prefpi.steering.settings import TrainSettings
    from lerobot_prefpi.steering.train import finetune

    tiny_dataset(tmp_path / "ds", n_episodes=2, episode_len=10, cond_episodes=())
    episodes = BranchedEpisodes({0: LeRobotDataset("local/tiny", root=tmp_path / "ds")}, "[cfg]")
    refs = [EpisodeRef(0, 0), EpisodeRef(0, 1)]
    moved = {}
    for decay in (0.0, 0.9):
        torch.manual_seed(0)
        model = _LinearOnState()
        start = model.lin.weight.detach().clone()
        finetune(model, lambda b: b, episodes, refs, [], TrainSettings(steps=30, batch_size=4, lr=0.05, warmup_steps=0,
                 ema_decay=decay), uncond_ratio=0.4, progress=False)
        moved[decay] = (model.lin.weight.detach() - start).norm().item()
    assert moved[0.0] > 0 and 0 < moved[0.9] < moved[0.0]
    with pytest.raises(ValueError, match=r"train.ema_decay.*\[0, 1\).*got 1.0"):
        TrainSettings(ema_decay=1.0)


def _tiny_branched_policy(tmp_path):
    """A tiny prefpi diffusion policy, its preprocessor, a 3-episode dataset (episode 1 in D+, 0 and 2 in
    D_acc) and one preprocessed mixed batch of 4 from it: (policy, pre, episodes, uncond, cond, batch)."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from helpers import features_of, tiny_diffusion_backbone
    from lerobot_prefpi.policy.configuration_prefpi import PrefPIConfig
    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy
    from lerobot_prefpi.policy.processor_prefpi import make_prefpi_pre_post_processors

    ds = tiny_dataset(tmp_path / "ds", n_episodes=3, episode_len=12, cond_episodes=(1,))
    inp, out = features_of(ds)
    torch.manual_seed(0)
    policy = PrefPIPolicy(PrefPIConfig(backbone=tiny_diffusion_backbone(), input_features=inp,
                                       output_features=out, device="cpu"))
    pre, _ = make_prefpi_pre_post_processors(policy.config, dataset_stats=ds.meta.stats)
    data = LeRobotDataset("local/tiny", root=tmp_path / "ds",
                          delta_timestamps=resolve_delta_timestamps(policy.config, ds.meta))
    episodes = BranchedEpisodes({0: data}, "[cfg]")
    uncond, cond = [EpisodeRef(0, 0), EpisodeRef(0, 2)], [EpisodeRef(0, 1)]
    batch = pre(next(iter(torch.utils.data.DataLoader(episodes, batch_size=4, sampler=BranchMixSampler(
        uncond, cond, {EpisodeRef(0, e): 12 for e in range(3)}, seed=0)))))
    return policy, pre, episodes, uncond, cond, batch


def test_reference_penalty_is_zero_at_the_reference_and_holds_the_fine_tune_to_it(tmp_path):
    """--train.reference_weight: the penalty is 0 for the policy against its own copy and > 0 once
    the weights moved; a fine-tune with it ends nearer the reference than one without; a negative
    weight is refused naming the field."""
    import copy

    from lerobot_prefpi.steering.settings import TrainSettings
    from lerobot_prefpi.steering.train import ReferencePenalty, finetune

    policy, pre, episodes, uncond, cond, batch = _tiny_branched_policy(tmp_path)
    reference = copy.deepcopy(policy).eval().requires_grad_(False)

    def penalty_of(p):  # after one training forward of p on the batch, as in finetune
        pen = ReferencePenalty(p, reference)
        try:
            p(batch)
            return pen(batch).item()
        finally:
            pen.close()

    assert penalty_of(policy) == 0.0
    with pytest.raises(RuntimeError, match="no UNet forward"):
        ReferencePenalty(policy, reference)(batch)

    def distance(weight):
        torch.manual_seed(1)
        p = copy.deepcopy(reference).train().requires_grad_(True)
        settings = TrainSettings(steps=15, batch_size=4, lr=1e-2, warmup_steps=0, reference_weight=weight)
        finetune(p, pre, episodes, uncond, cond, settings, uncond_ratio=0.4, progress=False, reference=reference)
        assert not p.backbone.diffusion.unet._forward_hooks  # the penalty's hook is removed
        torch.manual_seed(2)
        return penalty_of(p)

    free, held = distance(0.0), distance(100.0)
    assert free > 0 and held < 0.5 * free
    with pytest.raises(ValueError, match=r"train.reference_weight.*>= 0.*got -1"):
        TrainSettings(reference_weight=-1.0)
    with pytest.raises(ValueError, match=r"train.reference.*\('start', 'previous'\).*got 'last'"):
        TrainSettings(reference="last")


def test_reference_cond_weight_holds_the_preferred_branch_by_its_own_weight(tmp_path):
    """--train.reference_cond_weight: the reference penalty weighs the [cfg] branch's samples by it and the
    unconditional ones by --train.reference_weight; equal to it, the fine-tune is the plain hold's; 0 frees
    the [cfg] branch only (its samples pull the weights as without a hold, the unconditional ones stay
    held); bad values are refused naming the field."""
    import copy

    from lerobot_prefpi.steering.settings import TrainSettings
    from lerobot_prefpi.steering.train import finetune

    policy, pre, episodes, uncond, cond, batch = _tiny_branched_policy(tmp_path)
    reference = copy.deepcopy(policy).eval().requires_grad_(False)

    def fine_tune(**options):
        torch.manual_seed(1)
        p = copy.deepcopy(reference).train().requires_grad_(True)
        settings = TrainSettings(steps=6, batch_size=4, lr=1e-2, warmup_steps=0, **options)
        finetune(p, pre, episodes, uncond, cond, settings, uncond_ratio=0.4, progress=False, reference=reference)
        return p

    def branches_from_reference(p):  # each branch's mean squared distance from the reference, same noise
        out = []
        for condition in (0, 1):
            torch.manual_seed(4)
            noise = torch.randn_like(batch["action"])
            steps = torch.randint(0, reference.backbone.diffusion.noise_scheduler.config.num_train_timesteps,
                                  (batch["action"].shape[0],))
            cond_t = torch.full((batch["action"].shape[0],), condition)
            with torch.no_grad():
                mine = p.denoising_prediction(batch, noise, steps, condition=cond_t)
                ref = reference.denoising_prediction(batch, noise, steps, condition=cond_t)
            out.append(((mine - ref) ** 2).mean().item())
        return out

    flat = lambda p: torch.cat([q.detach().flatten() for q in p.parameters()])  # noqa: E731
    held = fine_tune(reference_weight=100.0)
    same = fine_tune(reference_weight=100.0, reference_cond_weight=100.0)
    assert torch.allclose(flat(same), flat(held), atol=1e-6)
    cond_free = fine_tune(reference_weight=100.0, reference_cond_weight=0.0)
    free = fine_tune()
    assert not torch.allclose(flat(cond_free), flat(held)) and not torch.allclose(flat(cond_free), flat(free))
    (_, c_held), (u_free, c_free) = branches_from_reference(held), branches_from_reference(cond_free)
    assert c_free > c_held  # the [cfg] branch left the reference further once its hold was off
    assert u_free < c_free  # the unconditional one, still held, stayed the nearer

    with pytest.raises(ValueError, match=r"train.reference_cond_weight.*>= 0.*got -1"):
        TrainSettings(reference_weight=1.0, reference_cond_weight=-1.0)
    with pytest.raises(ValueError, match=r"train.reference_cond_weight.*finite.*got nan"):
        TrainSettings(reference_weight=1.0, reference_cond_weight=float("nan"))
    with pytest.raises(ValueError, match=r"train.reference_cond_weight.*needs `train.reference_weight` > 0.*got 0.0"):
        TrainSettings(reference_cond_weight=0.3)


def test_held_weights_weigh_each_frames_reference_penalty(tmp_path):
    """BranchedEpisodes(held_weights=...) (--train.reference_learned's per-frame weights): each item carries its
    frame's weight (episodes without one: 1), the reference penalty counts each sample by it, a fine-tune whose
    weights are all 0 is a free one, all 1 the full hold; the share held is recorded."""
    import copy

    from lerobot_prefpi.steering.settings import TrainSettings
    from lerobot_prefpi.steering.train import ReferencePenalty, finetune

    policy, pre, episodes, uncond, cond, _ = _tiny_branched_policy(tmp_path)
    ramp = {EpisodeRef(0, e): torch.linspace(0.0, 1.0, 12) for e in (0, 1)}  # episode 2 has none: 1
    weighted = BranchedEpisodes(episodes.datasets, "[cfg]", held_weights=ramp)
    for ref in (EpisodeRef(0, 0), EpisodeRef(0, 2)):
        for frame in (0, 5, 11):
            held = weighted[Draw(ref, frame, False)]["reference_held"]
            expected = ramp[ref][frame] if ref in ramp else torch.tensor(1.0)
            assert held.dtype == torch.float32 and torch.equal(held, expected)
    raw = next(iter(torch.utils.data.DataLoader(weighted, batch_size=4, sampler=BranchMixSampler(
        uncond, cond, {EpisodeRef(0, e): 12 for e in range(3)}, seed=3))))
    raw.pop("reference_held")
    batch = pre(raw)

    reference = copy.deepcopy(policy).eval().requires_grad_(False)
    moved = copy.deepcopy(policy)
    with torch.no_grad():
        for p in moved.parameters():
            p.add_(0.05 * torch.randn_like(p))

    def penalty_of(held):
        pen = ReferencePenalty(moved, reference)
        try:
            torch.manual_seed(5)  # the same noise and timesteps for every call
            moved(batch)
            return pen(batch, held).item()
        finally:
            pen.close()

    full = penalty_of(None)
    assert full > 0
    assert penalty_of(torch.ones(4)) == pytest.approx(full, rel=1e-6)
    assert penalty_of(torch.zeros(4)) == 0.0
    assert penalty_of(torch.full((4,), 0.5)) == pytest.approx(full / 2, rel=1e-5)
    singles = [penalty_of((torch.arange(4) == i).float()) for i in range(4)]
    assert all(v > 0 for v in singles) and sum(singles) == pytest.approx(full, rel=1e-5)

    def fine_tune(weights, **options):
        torch.manual_seed(1)
        p = copy.deepcopy(reference).train().requires_grad_(True)
        settings = TrainSettings(steps=6, batch_size=4, lr=1e-2, warmup_steps=0, **options)
        data = BranchedEpisodes(episodes.datasets, "[cfg]", held_weights=weights)
        result = finetune(p, pre, data, uncond, cond, settings, uncond_ratio=0.4, progress=False, reference=reference)
        return torch.cat([q.detach().flatten() for q in p.parameters()]), result

    every = {EpisodeRef(0, e): torch.ones(12) for e in range(3)}
    free, free_result = fine_tune(None)
    held, held_result = fine_tune(None, reference_weight=100.0)
    none_held, none_result = fine_tune({ref: 0 * w for ref, w in every.items()}, reference_weight=100.0)
    all_held, all_result = fine_tune(every, reference_weight=100.0)
    some_held, some_result = fine_tune(ramp, reference_weight=100.0)
    assert torch.allclose(none_held, free) and torch.allclose(all_held, held)
    assert not torch.allclose(held, free)  # the hold acts, and the partial one differs from both
    assert not torch.allclose(some_held, free) and not torch.allclose(some_held, held)
    assert math.isnan(free_result.held_fraction) and held_result.held_fraction == 1.0
    assert none_result.held_fraction == 0.0 and all_result.held_fraction == 1.0
    assert 0.0 < some_result.held_fraction < 1.0
    # --train.reference_learned without the weights is refused, named
    unweighted = TrainSettings(steps=1, batch_size=4, warmup_steps=0, reference_weight=1.0, reference_learned=True)
    with pytest.raises(ValueError, match=r"train.reference_learned.*needs each frame's learned guidance weights"):
        finetune(copy.deepcopy(reference).train().requires_grad_(True), pre, episodes, uncond, cond, unweighted,
                 uncond_ratio=0.4, progress=False, reference=reference)


def test_a_run_recorded_with_removed_settings_at_their_old_defaults_resumes():
    """--train.branch_difference_weight, reference_noise_above, anchor_dataset, reference_state_above /
    reference_state_dim / reference_hold_before_s, --guidance_gate_below / --guidance_gate_dim and
    guidance.smooth_degree, smooth_from, carry_after_stop, the state gate, the near zone, unguided_dims and
    gate_off_scale (removed): a run's state that records them at their old defaults resumes as without them;
    recorded at anything else, they are a change, named."""
    import json
    from types import SimpleNamespace

    import draccus

    from lerobot_prefpi.policy.guidance import CFGConfig
    from lerobot_prefpi.steering.loop import _GONE, changed_settings
    from lerobot_prefpi.steering.settings import TrainSettings

    cfg = SimpleNamespace(train=TrainSettings(), guidance=CFGConfig(scale=8.0, stop=0.5))
    now = {"train.seed": 0, "guidance": json.loads(json.dumps(draccus.encode(cfg.guidance)))}
    hand_set = {"gate_dim": None, "gate_below": None, "gate_off_scale": 1.0, "unguided_dims": None,
                "near_feature": "observation.environment_state", "near_dims": None, "near_within": None,
                "near_units": None}
    old = {**now, "train.branch_difference_weight": 0.0, "train.reference_noise_above": 0.0,
           "train.anchor_dataset": None, "train.reference_state_above": None, "train.reference_state_dim": -1,
           "train.reference_hold_before_s": 0.0, "guidance_gate_below": None, "guidance_gate_dim": -1,
           "guidance": {**now["guidance"], "smooth_degree": None, "smooth_from": 0.0, "carry_after_stop": False,
                        **hand_set}}
    assert changed_settings(old, now, cfg) == {}
    # the hand-set regions at the values the hand-set recipe used: each a change, named
    for key, value in (("train.reference_state_above", 0.9), ("train.reference_state_dim", 0),
                       ("train.reference_hold_before_s", 1.0), ("guidance_gate_below", 0.9), ("guidance_gate_dim", 6)):
        assert changed_settings({**old, key: value}, now, cfg) == {key: (value, _GONE)}, key
    for field, value in (("gate_dim", -1), ("gate_below", 0.52), ("gate_off_scale", 0.0), ("unguided_dims", [6]),
                         ("near_feature", "observation.state"), ("near_dims", [0, 1, 7, 8]), ("near_within", 0.15),
                         ("near_units", [[0.1, 0.3]] * 4)):
        assert list(changed_settings({**old, "guidance": {**old["guidance"], field: value}}, now, cfg)) == [
            "guidance"], field
    assert changed_settings({**old, "train.branch_difference_weight": 0.1}, now, cfg) == {
        "train.branch_difference_weight": (0.1, _GONE)}
    assert changed_settings({**old, "train.anchor_dataset": "demos"}, now, cfg) == {
        "train.anchor_dataset": ("demos", _GONE)}
    carried = {**old, "guidance": {**old["guidance"], "carry_after_stop": True}}
    assert list(changed_settings(carried, now, cfg)) == ["guidance"]
    assert list(changed_settings({**old, "train.no_such_setting": 1}, now, cfg)) == ["train.no_such_setting"]
