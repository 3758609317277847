"""``--reward_model.fit=true``: a Bradley–Terry preference reward model, fit to every iteration's ranking.

The model reads what the policy observes, never the scorer's metric: per frame, the policy's observation features
(its normalised inputs with their history, camera embeddings included: ``steering/weights.py``'s
:class:`EpisodeFeatures`) and the normalised action chunk it took there (averaged over the chunk's time), and gives a
per-step reward ``r(s_t, a_t)`` (a small MLP on standardised inputs). An episode's return is the mean of its steps'
rewards, and the ranking's pairs are fit with the Bradley–Terry likelihood

    P(episode i preferred to episode j) = sigmoid(R_i - R_j),      R = mean_t r(s_t, a_t)

(Christiano et al. 2017, "Deep Reinforcement Learning from Human Preferences"). The pairs come from each
iteration's ranking: its successful rollouts in the ranking's order, every one of them above every failed one, and
the failed ones in the ranking's order; pairs compare rollouts of one iteration only (one policy's rollouts, the
scenes its ranking saw together).

Each iteration, after the selection, the model is warm-started from the previous iteration's and refit on every
iteration's labels so far, as the PrefPI paper's appendix does for its reward-model baselines ("we update the
reward model at every iteration using newly collected preference feedback"). A seeded ``held_out`` share of each
iteration's rollouts never enters the fit; the report gives

- ``held_out_accuracy``: the share of the held-out rollouts' pairs (this iteration's and every earlier one's) the
  refit model orders as the rankings did;
- ``next_accuracy``: before the refit, the previous iteration's model on all of this iteration's pairs (rollouts
  of a policy it never saw): how well the model generalises to the next policy.

Artefacts, written atomically (the phase is done when ``reward_model.json`` exists):
``iter_KKK/reward_model.safetensors`` (the module's state) and ``iter_KKK/reward_model.json`` (its shape and the
fit's report); :func:`load_reward_model` reads them back.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from lerobot_prefpi.io import atomic_write_bytes, atomic_write_json, read_json
from lerobot_prefpi.steering.buffers import EpisodeRef
from lerobot_prefpi.steering.settings import RewardModelSettings

MODEL_FILE = "reward_model.safetensors"
REPORT_FILE = "reward_model.json"

Pair = tuple[EpisodeRef, EpisodeRef]  # (preferred, other)


@dataclasses.dataclass
class RewardModelShape:
    """What a saved reward model needs to be rebuilt: per-frame input size and hidden width."""

    input_dim: int
    hidden_dim: int = 64

    def __post_init__(self) -> None:
        for name in ("input_dim", "hidden_dim"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"`reward_model.{name}` must be an integer >= 1, got {value!r}.")


class PreferenceRewardModel(nn.Module):
    """r(s, a): per-frame inputs (N, input_dim) -> rewards (N,); standardised by buffers set on the first fit."""

    def __init__(self, shape: RewardModelShape):
        super().__init__()
        self.shape = shape
        self.register_buffer("mean", torch.zeros(shape.input_dim))
        self.register_buffer("std", torch.ones(shape.input_dim))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))  # standardisation set
        self.net = nn.Sequential(nn.Linear(shape.input_dim, shape.hidden_dim), nn.SiLU(),
                                 nn.Linear(shape.hidden_dim, shape.hidden_dim), nn.SiLU(),
                                 nn.Linear(shape.hidden_dim, 1))

    def forward(self, x: Tensor) -> Tensor:
        return self.net((x - self.mean) / self.std).squeeze(-1)

    def set_standardisation(self, frames: Tensor) -> None:
        """Standardise by these frames' mean and spread (N, input_dim), once: a warm-started model keeps its own."""
        if bool(self.fitted):
            return
        self.mean.copy_(frames.mean(0))
        self.std.copy_(frames.std(0, unbiased=False).clamp_min(1e-3))
        self.fitted.fill_(True)

    def episode_returns(self, episodes: Sequence[Tensor]) -> Tensor:
        """Each episode's mean per-step reward: (L_i, input_dim) each -> (E,)."""
        lengths = torch.tensor([len(e) for e in episodes])
        rewards = self(torch.cat(list(episodes)))
        index = torch.repeat_interleave(torch.arange(len(episodes)), lengths)
        return torch.zeros(len(episodes), dtype=rewards.dtype).index_add_(0, index, rewards) / lengths


def rollout_inputs(features, refs: Sequence[EpisodeRef]) -> dict[EpisodeRef, Tensor]:
    """Each rollout's per-frame inputs (L, F + A): the policy's observation features and its action chunk there
    (``features``: a ``steering/weights.py`` :class:`EpisodeFeatures`, ref -> ((L, F), (L, A)))."""
    out = {}
    for ref in refs:
        obs, actions = features(ref)
        out[ref] = torch.cat([obs, actions], dim=1)
    return out


def frame_rewards(model: PreferenceRewardModel, features, refs: Sequence[EpisodeRef]) -> tuple[dict[EpisodeRef, Tensor],
                                                                                                float]:
    """The model's per-frame rewards of each rollout, (L,) each, scaled to unit spread over all their frames (only the
    scale: a shift would reward or punish episode length), and the scale. ``features`` as for :func:`rollout_inputs`."""
    inputs = rollout_inputs(features, refs)
    with torch.no_grad():
        rewards = {ref: model(inputs[ref].float()) for ref in refs}
    scale = float(torch.cat(list(rewards.values())).std(unbiased=False).clamp_min(1e-6))
    return {ref: r / scale for ref, r in rewards.items()}, scale


def chunk_rewards(rewards: Tensor, n: int, discount: float) -> Tensor:
    """Per-frame rewards (L,) summed over the chunks a policy executes (frames 0, n, 2n, ...) with the per-step
    discount, (ceil(L / n),); a last chunk shorter than n sums its own frames."""
    length = rewards.shape[0]
    steps = torch.arange(0, length, n)[:, None] + torch.arange(n)[None]  # (C, n)
    weights = discount ** torch.arange(n, dtype=rewards.dtype)
    return (rewards[steps.clamp(max=length - 1)] * weights * (steps < length)).sum(1)


def ranking_pairs(order: Sequence[int], successful: set[int] | Sequence[int], iteration: int) -> list[Pair]:
    """Every (preferred, other) pair of one iteration's ranking: the successful rollouts in the ranking's order above
    every failed one, the failed ones in the ranking's order."""
    ok = set(successful)
    ordered = [e for e in order if e in ok] + [e for e in order if e not in ok]
    return [(EpisodeRef(iteration, a), EpisodeRef(iteration, b))
            for i, a in enumerate(ordered) for b in ordered[i + 1:]]


def split_held_out(episodes: Sequence[int], share: float, seed: int) -> set[int]:
    """A seeded ``share`` of one iteration's episodes (at least 2 where share > 0 and 4 or more exist) left out
    of every fit."""
    if share <= 0 or len(episodes) < 4:
        return set()
    n = min(len(episodes) - 2, max(2, round(share * len(episodes))))
    rng = np.random.default_rng(seed)
    return {int(e) for e in rng.choice(np.asarray(sorted(episodes)), size=n, replace=False)}


def bradley_terry_loss(returns: Tensor, pairs: Tensor) -> Tensor:
    """Mean -log sigmoid(R_preferred - R_other) over ``pairs`` (P, 2) of indices into ``returns`` (E,)."""
    return nn.functional.softplus(returns[pairs[:, 1]] - returns[pairs[:, 0]]).mean()


def pairwise_accuracy(model: PreferenceRewardModel, frames: Mapping[EpisodeRef, Tensor],
                      pairs: Sequence[Pair]) -> float:
    """The share of ``pairs`` the model orders as the ranking did (ties count half); NaN without pairs."""
    if not pairs:
        return float("nan")
    refs = sorted({r for p in pairs for r in p})
    index = {r: i for i, r in enumerate(refs)}
    with torch.no_grad():
        returns = model.episode_returns([frames[r] for r in refs])
    diff = torch.tensor([float(returns[index[a]] - returns[index[b]]) for a, b in pairs])
    return float(((diff > 0).float() + 0.5 * (diff == 0).float()).mean())


def fit_reward_model(model: PreferenceRewardModel, frames: Mapping[EpisodeRef, Tensor], pairs: Sequence[Pair],
                     settings: RewardModelSettings, seed: int) -> list[float]:
    """Fit ``model`` to ``pairs`` (full batch, AdamW, ``settings.steps`` steps) in place; the loss per step."""
    if not pairs:
        raise ValueError("reward model: no ranked pairs to fit (every iteration needs 2 or more rollouts).")
    refs = sorted({r for p in pairs for r in p})
    index = {r: i for i, r in enumerate(refs)}
    episodes = [frames[r].float() for r in refs]
    model.set_standardisation(torch.cat(episodes))
    pair_index = torch.tensor([(index[a], index[b]) for a, b in pairs])
    torch.manual_seed(seed)
    optimizer = torch.optim.AdamW(model.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    losses = []
    model.train()
    for _ in range(settings.steps):
        loss = bradley_terry_loss(model.episode_returns(episodes), pair_index)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    model.eval()
    return losses


@dataclasses.dataclass
class IterationLabels:
    """One iteration's ranked rollouts: the ranking's order, the successful ones, and those held out of the fit."""

    iteration: int
    order: list[int]
    successful: list[int]
    held_out: set[int]

    def pairs(self, held_out: bool) -> list[Pair]:
        """The ranking's pairs among the held-out rollouts (True) or among the others (False)."""
        keep = [e for e in self.order if (e in self.held_out) == held_out]
        return ranking_pairs(keep, set(self.successful), self.iteration)


def fit_iteration_reward_model(frames: Mapping[EpisodeRef, Tensor], labels: Sequence[IterationLabels],
                               settings: RewardModelSettings, seed: int,
                               previous: PreferenceRewardModel | None = None) -> tuple[PreferenceRewardModel, dict]:
    """The reward model after the last of ``labels`` (iterations in order): ``previous`` (warm start) refit on every
    iteration's pairs outside the held-out rollouts; with the report (module docstring)."""
    newest = labels[-1]
    input_dim = int(next(iter(frames.values())).shape[-1])
    next_accuracy = float("nan")
    if previous is not None:
        if previous.shape.input_dim != input_dim:
            raise ValueError(f"reward model: the previous iteration's model reads {previous.shape.input_dim} inputs "
                             f"per frame, this iteration's rollouts give {input_dim}.")
        next_accuracy = pairwise_accuracy(previous, frames, ranking_pairs(newest.order, set(newest.successful),
                                                                          newest.iteration))
        model = PreferenceRewardModel(previous.shape)
        model.load_state_dict(previous.state_dict())
    else:
        model = PreferenceRewardModel(RewardModelShape(input_dim=input_dim, hidden_dim=settings.hidden_dim))
    train_pairs = [p for lab in labels for p in lab.pairs(held_out=False)]
    held_pairs = [p for lab in labels for p in lab.pairs(held_out=True)]
    losses = fit_reward_model(model, frames, train_pairs, settings, seed)
    report = {
        "shape": dataclasses.asdict(model.shape),
        "iterations": [lab.iteration for lab in labels],
        "pairs_fit": len(train_pairs), "pairs_held_out": len(held_pairs),
        "held_out_episodes": {str(lab.iteration): sorted(lab.held_out) for lab in labels},
        "loss_first": round(losses[0], 4), "loss_last": round(losses[-1], 4),
        "fit_accuracy": _rounded(pairwise_accuracy(model, frames, train_pairs)),
        "held_out_accuracy": _rounded(pairwise_accuracy(model, frames, held_pairs)),
        "next_accuracy": _rounded(next_accuracy),
        "warm_started": previous is not None,
    }
    return model, report


def _rounded(x: float) -> float | None:
    return None if math.isnan(x) else round(x, 4)


def save_reward_model(model: PreferenceRewardModel, report: dict, iter_dir: Path) -> dict:
    """Write the model's state, then its report (the phase's artefact) into ``iter_dir``; returns the report."""
    from safetensors.torch import save

    atomic_write_bytes(Path(iter_dir) / MODEL_FILE, save({k: v.contiguous() for k, v in model.state_dict().items()}))
    atomic_write_json(Path(iter_dir) / REPORT_FILE, report)
    return report


def load_reward_model(iter_dir: Path) -> PreferenceRewardModel:
    """The reward model :func:`save_reward_model` wrote into ``iter_dir``."""
    from safetensors.torch import load_file

    iter_dir = Path(iter_dir)
    report = read_json(iter_dir / REPORT_FILE)
    if report is None or not (iter_dir / MODEL_FILE).is_file():
        raise FileNotFoundError(f"{iter_dir}: no reward model ({REPORT_FILE} and {MODEL_FILE}).")
    model = PreferenceRewardModel(RewardModelShape(**report["shape"]))
    model.load_state_dict(load_file(iter_dir / MODEL_FILE))
    return model.eval()
