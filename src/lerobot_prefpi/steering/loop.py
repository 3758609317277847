"""The PrefPI iteration loop (the paper's Algorithm 1), resumable phase by phase.

    for k in 0..K-1:
        D_k      = rollout(pi_k, N)                         # iter_k/rollouts/, one file per episode
        ranking  = preference.rank(D_k)                     # iter_k/ranking.json
        D+_k     = top_fraction of Success(D_k) by ranking  # iter_k/selection.json
        D+       = FIFO(D+ ++ D+_k, buffer_size)
        D_acc    = D_acc ∪ Success(D_k)                     # iter_k/buffers.json
        dataset  = LeRobotDataset(D_k, scores, ranks, ...)  # iter_k/dataset/ (-> Hub branch iter_k)
        pi_{k+1} = finetune(pi_k; uncond on D_acc, [cfg] on D+, 0.4 : 1)
        save pi_{k+1} with guidance w                       # iter_k/pretrained_model/
        metrics                                             # iter_k/metrics.json
    if eval_rollouts:                                       # iter_K/: rollouts of pi_K + metrics.json
        D_K = rollout(pi_K, eval_rollouts)                  # (no ranking, no training)

``state.json`` records the last finished phase; ``--resume=true`` continues from there. Every
artefact is written atomically, rollouts episode by episode, so a kill at any point loses at
most the episode batch in flight and never asks for a ranking twice.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_prefpi.steering import report
from lerobot_prefpi.steering.buffers import Buffers, EpisodeRef
from lerobot_prefpi.policy.guidance import CFGConfig, GuidanceConfig
from lerobot_prefpi.ranking import (
    PreferenceSource,
    Ranking,
    RolloutSummary,
    effective_success,
    select_top_successful,
    validate_ranking,
)
from lerobot_prefpi.steering.checkpoints import load_policy, save_checkpoint, set_guidance
from lerobot_prefpi.steering.config import SteerConfig
from lerobot_prefpi.steering.datasets import episode_rows, push_iteration, write_iteration_dataset
from lerobot_prefpi.io import atomic_write_json, read_json
from lerobot_prefpi.steering.rollout import PolicyRunner, rollout_episodes
from lerobot_prefpi.steering.targets import max_episode_steps
from lerobot_prefpi.steering.train import BranchedEpisodes, TrainResult, finetune

logger = logging.getLogger(__name__)

PHASES = ("rollout", "rank", "select", "dataset", "train", "push", "done")


class SteeringRun:
    """One steering run in ``output_dir``; :meth:`run` executes (or resumes) all iterations."""

    def __init__(self, cfg: SteerConfig, targets: list, preference: PreferenceSource):
        self.cfg, self.targets, self.preference = cfg, targets, preference
        preference.top_fraction = cfg.top_fraction  # a person's page shows how many the driver will use
        self.out = Path(cfg.output_dir)
        self.state_path = self.out / "state.json"

    # ---- state -----------------------------------------------------------------------------

    def iter_dir(self, k: int) -> Path:
        return self.out / f"iter_{k:03d}"

    def _state(self) -> dict[str, Any]:
        return read_json(self.state_path, {"iteration": 0, "phase": None})

    def _mark(self, k: int, phase: str) -> None:
        atomic_write_json(self.state_path, {"iteration": k, "phase": phase,
                                            "start_policy": str(self.cfg.policy.pretrained_path)})

    def _done(self, k: int, phase: str) -> bool:
        st = self._state()
        if st["iteration"] > k:
            return True
        return st["iteration"] == k and st["phase"] is not None and PHASES.index(st["phase"]) >= PHASES.index(phase)

    def _policy_path(self, k: int) -> Path:
        """pi_k: the start policy for k = 0, else iteration k-1's checkpoint."""
        return Path(self.cfg.policy.pretrained_path) if k == 0 else self.iter_dir(k - 1) / "pretrained_model"

    # ---- the loop --------------------------------------------------------------------------

    def run(self) -> list[dict[str, Any]]:
        cfg = self.cfg
        self._check_output_dir()
        history = []
        for k in range(cfg.iterations):
            if self._done(k, "done"):
                m = read_json(self.iter_dir(k) / "metrics.json")
                if m.get("evaluation"):
                    raise ValueError(
                        f"{self.iter_dir(k)} holds the final-policy evaluation of a {k}-iteration run, so it "
                        f"cannot continue to --iterations={cfg.iterations}; start a new --output_dir with "
                        f"--policy.path={self._policy_path(k)}."
                    )
                history.append(m)
                continue
            history.append(self.iteration(k))
        if cfg.eval_rollouts:
            k = cfg.iterations
            done = self._done(k, "done")
            history.append(read_json(self.iter_dir(k) / "metrics.json") if done else self.evaluate(k))
        report.summarize(self.out, history, metric=getattr(cfg.preference, "metric", None),
                         path_plot=self.targets[0].path_plot)
        return history

    def iteration(self, k: int) -> dict[str, Any]:
        cfg, d = self.cfg, self.iter_dir(k)
        logger.info("=== iteration %d/%d: %s", k + 1, cfg.iterations, d)
        clock = _PhaseClock()
        with clock("load"):
            policy, pre, post = load_policy(self._policy_path(k), device=cfg.device,
                                            guidance=self._deployed_guidance() if k == 0 else None,
                                            condition_path=cfg.condition_path)
        task = self.targets[0].task

        with clock("rollout"):
            records = self._rollouts(k, policy, pre, post, task)             # D_k
        success = self._success(records)
        with clock("rank"):
            ranking = self._rank(k, records, success)                         # user / scorer
        preferred, buffers = self._select(k, ranking, success)               # D+_k, D+, D_acc
        with clock("dataset"):
            if not self._done(k, "dataset"):
                rows = episode_rows(records, k, ranking, preferred, success)
                write_iteration_dataset(records, d / "dataset", repo_id=cfg.dataset.repo_id, task=task,
                                        fps=int(getattr(self.targets[0], "fps", 10)), rows=rows,
                                        use_videos=cfg.dataset.use_videos)
                self._mark(k, "dataset")
        with clock("train"):
            train = self._train(k, policy, pre, post, buffers)               # pi_{k+1}
        with clock("push"):
            if not self._done(k, "push"):
                if cfg.dataset.push_to_hub:
                    push_iteration(d / "dataset", cfg.dataset.repo_id, k, private=cfg.dataset.private)
                    if cfg.dataset.push_checkpoints:
                        _push_checkpoint(d / "pretrained_model", f"{cfg.dataset.repo_id}-policy", k,
                                         cfg.dataset.private)
                self._mark(k, "push")
        metrics = report.iteration_metrics(k, records, success, ranking, preferred, buffers, train)
        metrics["timing_s"] = clock.seconds  # this process's wall time per phase (a resumed phase counts 0)
        atomic_write_json(d / "metrics.json", metrics)
        self._mark(k, "done")
        report.log_iteration(metrics)
        return metrics

    def evaluate(self, k: int) -> dict[str, Any]:
        """Roll out pi_k (the final policy) ``eval_rollouts`` times; no ranking, no training."""
        cfg, d = self.cfg, self.iter_dir(k)
        logger.info("=== evaluation of the final policy pi_%d: %d rollouts -> %s", k, cfg.eval_rollouts, d)
        clock = _PhaseClock()
        with clock("load"):
            policy, pre, post = load_policy(self._policy_path(k), device=cfg.device)
        with clock("rollout"):
            records = self._rollouts(k, policy, pre, post, self.targets[0].task, n=cfg.eval_rollouts)
        success = self._success(records)
        buffers = Buffers.from_json(read_json(self.iter_dir(k - 1) / "buffers.json"))
        metrics = report.iteration_metrics(k, records, success, None, [], buffers, None)
        metrics["evaluation"] = True
        metrics["timing_s"] = clock.seconds
        atomic_write_json(d / "metrics.json", metrics)
        self._mark(k, "done")
        report.log_iteration(metrics)
        return metrics

    # ---- phases ----------------------------------------------------------------------------

    def _rollouts(self, k, policy, pre, post, task, n: int | None = None):
        cfg = self.cfg
        _check_features(policy, self.targets[0])
        runner = PolicyRunner(policy, pre, post, task)
        max_steps = cfg.max_steps or max_episode_steps(self.targets[0])
        records = rollout_episodes(self.targets, runner, n or cfg.rollouts, self.iter_dir(k) / "rollouts",
                                   seed=cfg.seed + 100_000 * k, max_steps=max_steps, reset_act=runner.reset,
                                   progress=cfg.progress, desc=f"iter {k} rollouts",
                                   render=self.preference.wants_video,
                                   post_success_steps=cfg.post_success_steps)
        if not self._done(k, "rollout"):
            self._mark(k, "rollout")
        return records

    def _success(self, records) -> dict[int, bool]:
        # A target without a detector returns None: it is then a person's call (ranking overrides).
        return {r.episode: bool(r.success) for r in records}

    def _rank(self, k, records, success) -> Ranking:
        path = self.iter_dir(k) / "ranking.json"
        if path.is_file():  # never ask twice
            return Ranking.from_json(read_json(path))
        summaries = [RolloutSummary(episode=r.episode, success=success[r.episode], metrics=r.metrics,
                                    length=r.length) for r in records]
        ranking = self.preference.rank(k, summaries, self.iter_dir(k))
        ranking.order = validate_ranking(ranking.order, [r.episode for r in records],
                                         what=f"ranking from preference source {self.preference.name!r}")
        atomic_write_json(path, ranking.to_json())
        self._mark(k, "rank")
        return ranking

    def _select(self, k, ranking: Ranking, success) -> tuple[list[int], Buffers]:
        d = self.iter_dir(k)
        if self._done(k, "select") and (d / "buffers.json").is_file():
            return read_json(d / "selection.json")["preferred"], Buffers.from_json(read_json(d / "buffers.json"))
        prev = self.iter_dir(k - 1) / "buffers.json"
        buffers = Buffers.from_json(read_json(prev)) if k > 0 else Buffers(
            preferred_size=self.cfg.buffer_size, negative_size=self.cfg.dpo.negative_buffer_size)
        ok = effective_success(success, ranking.success_overrides)
        preferred = select_top_successful(ranking, success, self.cfg.top_fraction)
        if not preferred:
            logger.warning("iteration %d: no successful rollout; D+ and D_acc stay as they were "
                           "(training continues on the existing buffers, or is skipped if both are empty).", k)
        # The lowest-ranked rollouts (as many as were preferred) feed the DPO baseline's negatives.
        bottom = [e for e in ranking.order if e not in set(preferred)][-len(preferred):] if preferred else []
        buffers.add_iteration([EpisodeRef(k, e) for e in ranking.order if ok.get(e)],
                              [EpisodeRef(k, e) for e in preferred], [EpisodeRef(k, e) for e in bottom])
        atomic_write_json(d / "selection.json", {"preferred": preferred,
                                                  "successful": sorted(e for e, v in ok.items() if v)})
        atomic_write_json(d / "buffers.json", buffers.to_json())
        self._mark(k, "select")
        return preferred, buffers

    def _train(self, k, policy, pre, post, buffers: Buffers) -> TrainResult | None:
        d, cfg = self.iter_dir(k), self.cfg
        if self._done(k, "train"):
            return _read_train(d)
        if not buffers.accumulated and not buffers.preferred:
            logger.warning("iteration %d: D_acc and D+ are empty; pi_{k+1} = pi_k (checkpoint copied).", k)
            save_checkpoint(policy, pre, post, d / "pretrained_model")
            atomic_write_json(d / "train.json", {"steps": 0, "losses": [], "cond_fraction": math.nan})
            self._mark(k, "train")
            return None
        from lerobot.datasets.factory import resolve_delta_timestamps
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        iterations = sorted({r.iteration for r in [*buffers.accumulated, *buffers.preferred, *buffers.negative]})
        meta = LeRobotDataset(cfg.dataset.repo_id, root=self.iter_dir(iterations[0]) / "dataset").meta
        delta = resolve_delta_timestamps(policy.config, meta)
        datasets = {it: LeRobotDataset(cfg.dataset.repo_id, root=self.iter_dir(it) / "dataset", delta_timestamps=delta)
                    for it in iterations}
        episodes = BranchedEpisodes(datasets, policy.config.condition_token, cache_mb=cfg.train.cache_mb)
        if cfg.method == "dpo" and buffers.preferred and buffers.negative:
            from lerobot_prefpi.steering.dpo import dpo_finetune

            result = dpo_finetune(policy, pre, episodes, list(buffers.preferred), list(buffers.negative),
                                  cfg.train, cfg.dpo, progress=cfg.progress, desc=f"iter {k} dpo")
        else:
            if cfg.method == "prefpi":
                uncond, cond = buffers.accumulated, list(buffers.preferred)
            else:  # ifbc (and dpo without pairs yet): behaviour cloning of D+, no condition, no guidance
                uncond, cond = list(buffers.preferred) or buffers.accumulated, []
            result = finetune(policy, pre, episodes, uncond, cond, cfg.train, uncond_ratio=cfg.uncond_ratio,
                              mix=cfg.mix, progress=cfg.progress, desc=f"iter {k} train")
        set_guidance(policy, self._deployed_guidance())  # pi_{k+1}'s guidance (baselines: the uncond branch)
        if cfg.action_margin is not None:
            self._widen_action_bounds(k, policy, pre, buffers)
        save_checkpoint(policy, pre, post, d / "pretrained_model")
        atomic_write_json(d / "train.json", {"steps": result.steps, "losses": result.losses,
                                             "cond_fraction": result.cond_fraction})
        self._mark(k, "train")
        return result

    def _widen_action_bounds(self, k: int, policy, pre, buffers: Buffers) -> None:
        """pi_{k+1} may sample ``action_margin`` beyond the furthest action of any successful rollout."""
        from lerobot_prefpi.steering.action_range import normalized_actions, widened_bounds

        backbone = policy.config.backbone
        if policy.config.is_flow or not getattr(backbone, "clip_sample", False) or not buffers.accumulated:
            logger.warning("iteration %d: --action_margin applies to diffusion policies that clip their samples "
                           "and needs successful rollouts; bounds left as they are.", k)
            return
        dirs = {it: self.iter_dir(it) / "rollouts" for it in {r.iteration for r in buffers.accumulated}}
        actions = normalized_actions(dirs, buffers.accumulated, pre)
        policy.config.action_bounds = widened_bounds(actions, float(backbone.clip_sample_range), self.cfg.action_margin)
        logger.info("iteration %d: pi_%d samples within action_bounds %s (normalised units)", k, k + 1,
                    [[round(lo, 3), round(hi, 3)] for lo, hi in policy.config.action_bounds])

    def _deployed_guidance(self) -> GuidanceConfig:
        """PrefPI deploys --guidance; the baselines their unconditional branch (w = 0)."""
        return self.cfg.guidance if self.cfg.method == "prefpi" else CFGConfig(scale=0.0)

    def _check_output_dir(self) -> None:
        st = read_json(self.state_path)
        if st is None:
            self.out.mkdir(parents=True, exist_ok=True)
            return
        if not self.cfg.resume:
            raise FileExistsError(
                f"`output_dir` {self.out} already holds a steering run (state: iteration {st['iteration']}, "
                f"phase {st['phase']}). Pass --resume=true to continue it, or choose another --output_dir."
            )
        if st.get("start_policy") and st["start_policy"] != str(self.cfg.policy.pretrained_path):
            raise ValueError(
                f"--resume: {self.out} was started from {st['start_policy']}, not {self.cfg.policy.pretrained_path}."
            )
        logger.info("resuming %s at iteration %d after phase %s", self.out, st["iteration"], st["phase"])


class _PhaseClock:
    """Wall time per phase: ``with clock("train"): ...``; ``clock.seconds`` = {phase: s}."""

    def __init__(self):
        self.seconds: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, phase: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[phase] = round(self.seconds.get(phase, 0.0) + time.perf_counter() - t0, 3)


def _read_train(d: Path) -> TrainResult | None:
    data = read_json(d / "train.json")
    if not data or not data["steps"]:
        return None
    return TrainResult(steps=data["steps"], losses=data["losses"], cond_fraction=data["cond_fraction"])


def _push_checkpoint(path: Path, repo_id: str, k: int, private: bool | None) -> None:
    from huggingface_hub import HfApi

    from lerobot_prefpi.steering.datasets import branch_name

    api = HfApi()
    api.create_repo(repo_id, repo_type="model", exist_ok=True, private=private)
    api.create_branch(repo_id, branch=branch_name(k), repo_type="model", exist_ok=True)
    api.upload_folder(repo_id=repo_id, folder_path=str(path), repo_type="model", revision=branch_name(k),
                      commit_message=f"PrefPI iteration {k} checkpoint")


def _check_features(policy, target) -> None:
    """The policy's input features must be produced by the target (names and shapes)."""
    from lerobot_prefpi.steering.rollout import flatten_observation

    space = getattr(target, "observation_space", None)
    if space is None:
        return
    sample = flatten_observation(space.sample())
    for key, feat in (policy.config.input_features or {}).items():
        if key not in sample:
            raise ValueError(
                f"the policy needs input feature {key!r} but the target provides {sorted(sample)}; "
                "pick a matching --env.obs_type / --gym.obs_map, or a policy trained on this target."
            )
        shape = tuple(np.asarray(sample[key]).shape)
        want = tuple(feat.shape)
        if key.startswith("observation.image"):
            shape = (shape[2], shape[0], shape[1])  # HWC -> CHW
        if shape != want:
            raise ValueError(f"input feature {key!r}: the policy expects shape {want}, the target gives {shape}.")
