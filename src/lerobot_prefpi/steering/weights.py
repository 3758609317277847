"""``--weights.learned=true``: each iteration, where to guide, estimated from the ranked rollouts.

After the selection, the driver fits the policy's guidance weights m(s, d) (``policy/guidance_weights.py``)
on every successful rollout so far: region by region, within each iteration the rollouts its ranking
preferred against its other successful ones, the iterations added up, calibrated by ``null_draws`` stand-ins
(from each iteration as many of its successful rollouts as its ranking preferred), and held back where the
failed rollouts of those iterations went further the preferred way than the successful ones. Every frame
contributes its observation features as the policy computes them (its normalised inputs with their history;
camera embeddings included) and its action chunk (the policy's action indices, normalised, averaged over the
chunk's time). The regions are the first fit's, kept for the whole run. The fitted weights

- are deployed with pi_{k+1} (saved in its checkpoint): w(s, d) = 1 + (w - 1) m(s, d) per chunk;
- with ``--train.reference_learned=true``, weigh the reference penalty per training frame by
  ``1 - max_d m(s, d)``: the frames where the preference lives train free, the others are held to pi_0.

Artefacts, written atomically (the phase is done when ``weights.json`` exists):
``iter_KKK/guidance_weights.safetensors``
(the module's buffers) and ``iter_KKK/weights.json`` (its config and the fit's report: per region the
episodes on each side, D+'s t and m per action dimension; the null's threshold; the mean m over D+'s frames
and the others').
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from lerobot_prefpi.io import atomic_write_bytes, atomic_write_json
from lerobot_prefpi.policy.guidance_weights import GuidanceWeights, GuidanceWeightsConfig, fit_guidance_weights
from lerobot_prefpi.steering.action_range import normalizer
from lerobot_prefpi.steering.buffers import EpisodeRef
from lerobot_prefpi.steering.rollout import load_episode
from lerobot_prefpi.steering.settings import WeightsSettings

WEIGHTS_FILE = "guidance_weights.safetensors"


class EpisodeFeatures:
    """Observation features and chunk targets of rollout episodes, as a policy sees them (cached per episode).

    Args:
        policy: a ``PrefPIPolicy`` with the diffusion backbone (its ``guidance_features``).
        preprocessor: its LeRobot preprocessor (the normalisation stats).
        rollout_dirs: iteration -> ``iter_KKK/rollouts``.
    """

    def __init__(self, policy, preprocessor, rollout_dirs: dict[int, Path]):
        self.policy, self.rollout_dirs = policy, rollout_dirs
        self.norm = normalizer(preprocessor)
        cfg = policy.config
        self.obs_offsets = np.asarray(cfg.observation_delta_indices or [0])
        self.action_offsets = np.asarray(cfg.action_delta_indices)
        self.keys = [k for k in (cfg.input_features or {}) if k.startswith("observation.")]
        self._cache: dict[EpisodeRef, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}

    def __call__(self, ref: EpisodeRef) -> tuple[torch.Tensor, torch.Tensor]:
        """(features (L, F), targets (L, A)) of one episode's frames."""
        return self._cached(ref)[:2]

    def actions(self, ref: EpisodeRef) -> torch.Tensor:
        """The actions one episode executed, normalised as the policy's outputs, (L, A)."""
        return self._cached(ref)[2]

    def _cached(self, ref: EpisodeRef) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if ref not in self._cache:
            self._cache[ref] = self._compute(ref)
        return self._cache[ref]

    @torch.no_grad()
    def _compute(self, ref: EpisodeRef) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        from lerobot.processor import TransitionKey, create_transition

        frames = load_episode(self.rollout_dirs[ref.iteration], ref.episode).frames
        missing = [k for k in [*self.keys, "action"] if k not in frames]
        if missing:
            raise ValueError(f"guidance weights: rollout {ref} lacks {missing}, which the policy reads (it has "
                             f"{sorted(frames)}).")
        length = len(frames["action"])
        obs = {}
        for key in self.keys:
            value = torch.from_numpy(np.asarray(frames[key]))
            if key.startswith("observation.image"):  # (L, H, W, 3) uint8 -> (L, 3, H, W) float in [0, 1]
                value = value.permute(0, 3, 1, 2).float() / 255.0
            obs[key] = value.float()
        out = self.norm(create_transition(observation=obs, action=torch.from_numpy(frames["action"]).float()))
        obs, action = out[TransitionKey.OBSERVATION], out[TransitionKey.ACTION]
        t = np.arange(length)
        hist = torch.from_numpy(np.clip(t[:, None] + self.obs_offsets[None], 0, length - 1))  # (L, n_obs)
        chunk = torch.from_numpy(np.clip(t[:, None] + self.action_offsets[None], 0, length - 1))  # (L, horizon)
        targets = action[chunk].mean(1)  # (L, A)
        device = next(iter(self.policy.parameters())).device
        features = []
        for start in range(0, length, 256):
            rows = hist[start:start + 256]
            batch = {k: v[rows].to(device) for k, v in obs.items()}
            features.append(self.policy.guidance_features(batch).float().cpu())
        return torch.cat(features), targets.float(), action.float()


def fit_iteration_weights(features: EpisodeFeatures, accepted: Sequence[EpisodeRef], preferred: Sequence[EpisodeRef],
                          pool: Sequence[EpisodeRef], settings: WeightsSettings, seed: int, action_dim: int,
                          ranked: Sequence[EpisodeRef] | None = None, failed: Sequence[EpisodeRef] = (),
                          regions_from: GuidanceWeights | None = None) -> tuple[GuidanceWeights, dict]:
    """Fit m on every successful rollout (``pool``, D+ and the accepted ones): per iteration, the episodes its ranking
    preferred (``ranked``; default D+) against its others, calibrated by ``null_draws`` stand-ins for them
    (:func:`null_draws`); not where the ``failed`` rollouts went further the preferred way."""
    if not accepted or not preferred:
        raise ValueError(f"guidance weights need accepted and preferred episodes, got {len(accepted)} and "
                         f"{len(preferred)}.")
    ranked = list(preferred) if ranked is None else list(ranked)
    rng = np.random.default_rng(seed)
    episodes = sorted(set(pool) | set(preferred) | set(accepted) | set(ranked) | set(failed))
    index = {r: i for i, r in enumerate(episodes)}
    rows = [features(r) for r in episodes]
    x = torch.cat([f for f, _ in rows])
    y = torch.cat([t for _, t in rows])
    episode = torch.cat([torch.full((len(f),), i, dtype=torch.long) for i, (f, _) in enumerate(rows)])

    def mask(refs) -> torch.Tensor:
        out = torch.zeros(len(episodes), dtype=torch.bool)
        out[[index[r] for r in refs]] = True
        return out

    successful = [r for r in episodes if r not in set(failed)]
    draws = [mask(d) for d in null_draws(ranked, successful, settings.null_draws, rng)]
    strata = torch.tensor([r.iteration for r in episodes])
    config = GuidanceWeightsConfig(feature_dim=int(x.shape[1]), action_dim=action_dim, regions=settings.regions)
    module, fit = fit_guidance_weights(config, x, y, episode, mask(preferred), mask(accepted), draws, strata=strata,
                                       ranked=mask(ranked), failed=mask(failed) if failed else None,
                                       regions_from=regions_from,
                                       t_floor=settings.t_floor, t_span=settings.t_span,
                                       null_quantile=settings.null_quantile, min_episodes=settings.min_episodes,
                                       seed=seed)
    with torch.no_grad():
        m = module(x)
    is_pref = mask(preferred)[episode]
    report = fit.to_json() | {
        "episodes_accepted": len(accepted), "episodes_preferred": len(preferred), "episodes_ranked": len(ranked),
        "episodes": len(episodes), "episodes_failed": len(failed),
        "mean_weight_preferred": [round(float(v), 4) for v in m[is_pref].mean(0)],
        "mean_weight_others": [round(float(v), 4) for v in m[~is_pref].mean(0)] if bool((~is_pref).any()) else None,
    }
    return module, report


def null_draws(preferred: Sequence[EpisodeRef], pool: Sequence[EpisodeRef], n: int,
               rng: np.random.Generator) -> list[list[EpisodeRef]]:
    """``n`` random stand-ins for D+: from each iteration, as many of its successful rollouts (``pool``, D+'s
    own included) as D+ holds from it. They share D+'s mix of policies (the FIFO buffer holds older
    iterations' rollouts), so they differ from the accepted episodes by that drift as D+ does, and from D+ by
    the ranking alone; with no preference in the ranking, D+ is one more such draw."""
    by_iteration: dict[int, list[EpisodeRef]] = {}
    for r in sorted(set(pool) | set(preferred)):
        by_iteration.setdefault(r.iteration, []).append(r)
    wanted: dict[int, int] = {}
    for r in preferred:
        wanted[r.iteration] = wanted.get(r.iteration, 0) + 1
    draws = []
    for _ in range(n):
        draw = []
        for it, k in sorted(wanted.items()):
            options = by_iteration[it]
            draw += [options[i] for i in rng.choice(len(options), size=min(k, len(options)), replace=False)]
        draws.append(sorted(draw))
    return draws


def frame_weights(module: GuidanceWeights, features: EpisodeFeatures,
                  episodes: Sequence[EpisodeRef]) -> dict[EpisodeRef, torch.Tensor]:
    """Per training episode, each frame's m, (L, D)."""
    with torch.no_grad():
        return {r: module(features(r)[0]) for r in episodes}


def save_weights(module: GuidanceWeights, report: dict, iter_dir: Path) -> dict:
    """``guidance_weights.safetensors`` then ``weights.json`` (the phase's artefact), both atomically; returns the
    json written."""
    from safetensors.torch import save

    tensors = {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}
    atomic_write_bytes(iter_dir / WEIGHTS_FILE, save(tensors))
    data = {"config": dataclasses.asdict(module.config), "report": report}
    atomic_write_json(iter_dir / "weights.json", data)
    return data


def load_weights(iter_dir: Path, data: dict) -> GuidanceWeights:
    """The module ``save_weights`` wrote in ``iter_dir``."""
    from safetensors.torch import load_file

    module = GuidanceWeights(GuidanceWeightsConfig(**data["config"]))
    module.load_state_dict(load_file(str(iter_dir / WEIGHTS_FILE)))
    return module


__all__ = ["EpisodeFeatures", "fit_iteration_weights", "frame_weights", "load_weights", "null_draws", "save_weights"]
