"""The PrefPI iteration loop (the paper's Algorithm 1), resumable phase by phase.

    for k in 0..K-1:
        D_k      = rollout(pi_k, N)                         # iter_k/rollouts/, one file per episode
        ranking  = preference.rank(D_k)                     # iter_k/ranking.json
        D+_k     = top_fraction of Success(D_k) by ranking  # iter_k/selection.json
        D+       = FIFO(D+ ++ D+_k, buffer_size)
        D_acc    = D_acc ∪ Success(D_k)                     # iter_k/buffers.json
        dataset  = LeRobotDataset(D_k, scores, ranks, ...)  # iter_k/dataset/ (-> Hub branch iter_k)
        pi_{k+1} = finetune(pi_k; uncond on D_acc, [cfg] on D+, 0.4 : 1)
        save pi_{k+1} with guidance w                       # iter_k/pretrained_model/ + train.json
        metrics                                             # iter_k/metrics.json
    if eval_rollouts:                                       # iter_K/: rollouts of pi_K + metrics.json
        D_K = rollout(pi_K, eval_rollouts)                  # (no ranking, no training)
        if eval_base:                                       # iter_K/base_rollouts/ + base_metrics.json:
            rollout(pi_0, eval_rollouts, D_K's env seeds)   # the base on the final evaluation's scenes

Resume has one rule: a phase is finished when its artefact exists (``ARTEFACTS``; the rollouts
when every episode file does), and every artefact is written atomically, the phase's last act.
So ``--resume=true`` redoes exactly the phases whose artefact is missing, a kill at any point
loses at most the episode batch in flight, and a ranking once written is never asked for again.
``state.json`` records the run's starting policy and its progress (for people and for
``--resume`` checks); it does not decide what is skipped. ``config.json`` records the run's whole
configuration (the recipe file with the command line's changes).

Across processes (``accelerate launch --num_processes N lerobot-prefpi-steer ...``): the main
process rolls out, ranks, selects and writes everything; every process fine-tunes its share of each
batch (DDP through accelerate, gradients averaged); the processes meet before and after each
fine-tune, and after each iteration.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_prefpi.io import atomic_write_json, read_json
from lerobot_prefpi.policy.guidance import (
    REMOVED_GUIDANCE_FIELDS,
    CFGConfig,
    GuidanceConfig,
    move_guidance_fields,
)
from lerobot_prefpi.policy.sampler import SamplerConfig
from lerobot_prefpi.ranking import (
    PreferenceSource,
    Ranking,
    RolloutSummary,
    effective_success,
    select_top_successful,
    validate_ranking,
)
from lerobot_prefpi.steering import report
from lerobot_prefpi.steering.buffers import Buffers, EpisodeRef
from lerobot_prefpi.steering.checkpoints import load_policy, save_checkpoint, set_guidance, set_sampler
from lerobot_prefpi.steering.config import REMOVED_RUN_SETTINGS, SteerConfig
from lerobot_prefpi.steering.datasets import episode_rows, push_iteration, write_iteration_dataset
from lerobot_prefpi.steering.methods import finetune_method
from lerobot_prefpi.steering.preferences import MetricPreference
from lerobot_prefpi.steering.rollout import EpisodeRecord, PolicyRunner, finished_episodes, rollout_episodes
from lerobot_prefpi.steering.settings import REMOVED_TRAIN_SETTINGS, TrainSettings
from lerobot_prefpi.steering.targets import RolloutTarget, max_episode_steps
from lerobot_prefpi.steering.train import TrainResult

logger = logging.getLogger(__name__)

# phase -> the artefact (relative to iter_KKK/) whose presence means the phase finished
ARTEFACTS = {
    "rank": "ranking.json",
    "select": "buffers.json",  # after selection.json
    "dataset": "dataset/meta/info.json",  # the dataset dir is moved into place complete
    "weights": "weights.json",  # --weights.learned: after guidance_weights.safetensors
    "reward": "reward_model.json",  # --reward_model.fit: after reward_model.safetensors
    "train": "train.json",  # after pretrained_model/
    "push": "push.json",
    "done": "metrics.json",
}
BASE_EVAL = "base_metrics.json"  # iter_K/: pi_0 on the final evaluation's env seeds (--eval_base)


class PushError(RuntimeError):
    """A push to the Hub failed after huggingface_hub's own retries; the local data is intact."""


class SteeringRun:
    """One steering run in ``output_dir``; :meth:`run` executes (or resumes) all iterations."""

    def __init__(self, cfg: SteerConfig, targets: list[RolloutTarget], preference: PreferenceSource):
        import torch
        from accelerate import PartialState

        self.cfg, self.targets, self.preference = cfg, targets, preference
        preference.top_fraction = cfg.top_fraction  # a person's page shows how many the driver will use
        self.out = Path(cfg.output_dir)
        self.state_path = self.out / "state.json"
        cpu = str(cfg.device or "").startswith("cpu") or not torch.cuda.is_available()
        self.procs = PartialState(cpu=cpu)  # one process unless launched with accelerate / torchrun
        self.main = self.procs.is_main_process

    def iter_dir(self, k: int) -> Path:
        return self.out / f"iter_{k:03d}"

    def finished(self, k: int, phase: str) -> bool:
        """Whether iteration ``k``'s ``phase`` has run (its artefact exists)."""
        return (self.iter_dir(k) / ARTEFACTS[phase]).is_file()

    def _policy_path(self, k: int) -> Path:
        """pi_k: the start policy for k = 0, else iteration k-1's checkpoint."""
        return Path(self.cfg.policy.pretrained_path) if k == 0 else self.iter_dir(k - 1) / "pretrained_model"

    # ---- the loop --------------------------------------------------------------------------

    def run(self) -> list[dict[str, Any]]:
        cfg = self.cfg
        if self.main:
            self._check_output_dir()
            self._record_config()
        self.procs.wait_for_everyone()
        history = []
        for k in range(cfg.iterations):
            if self.finished(k, "done"):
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
        if cfg.eval_rollouts and self.main:
            k = cfg.iterations
            history.append(read_json(self.iter_dir(k) / "metrics.json") if self.finished(k, "done")
                           else self.evaluate(k))
        base_same_scenes = self.evaluate_base(cfg.iterations) if cfg.eval_base and self.main else None
        if self.main:
            metric = cfg.preference.metric if isinstance(cfg.preference, MetricPreference) else None
            report.summarize(self.out, history, metric=metric, path_plot=self.targets[0].path_plot,
                             metric_label=getattr(self.targets[0], "metric_labels", {}).get(metric),
                             base_same_scenes=base_same_scenes)
        self.procs.wait_for_everyone()
        return history

    def iteration(self, k: int) -> dict[str, Any]:
        """Algorithm 1's body for iteration k; each phase is skipped when its artefact exists."""
        logger.info("=== iteration %d/%d: %s", k + 1, self.cfg.iterations, self.iter_dir(k))
        clock = _PhaseClock()
        with clock("load"):
            policy, pre, post = self._load(k)                                # pi_k
        if not self.main:  # another process of a multi-process run: the fine-tune only
            self.procs.wait_for_everyone()
            buffers = Buffers.from_json(read_json(self.iter_dir(k) / ARTEFACTS["select"]))
            weights = self._weights(k, policy, pre, buffers)
            self._train(k, *self._train_start(k, policy, pre, post), buffers, weights)
            self.procs.wait_for_everyone()
            return {}
        with clock("rollout"):
            records = self._rollouts(k, policy, pre, post, self.cfg.rollouts)   # D_k
        success = {r.episode: bool(r.success) for r in records}  # None (no detector): a person marks it
        with clock("rank"):
            ranking = self._rank(k, records, success)                         # a person / a scorer
        preferred, buffers = self._select(k, ranking, success)               # D+_k, D+, D_acc
        with clock("dataset"):
            self._dataset(k, records, ranking, preferred, success)            # -> LeRobot dataset
        with clock("weights"):
            weights = self._weights(k, policy, pre, buffers)                 # where to guide (--weights.learned)
        with clock("reward"):
            reward = self._reward_model(k, policy, pre)                      # --reward_model.fit
        self.procs.wait_for_everyone()
        with clock("train"):
            train = self._train(k, *self._train_start(k, policy, pre, post), buffers, weights)  # pi_{k+1}
        with clock("push"):
            self._push(k)                                                     # -> Hub
        metrics = report.iteration_metrics(k, records, success, ranking, preferred, buffers, train)
        if reward is not None:
            keys = ("held_out_accuracy", "next_accuracy", "fit_accuracy", "pairs_fit", "pairs_held_out")
            metrics["reward_model"] = {key: reward[key] for key in keys}
        method_keys = {"dsrl": ("transitions", "reward_actor", "reward_base", "noise_critic_actor_minus_base", "alpha"),
                       "fdpp": ("online_rollouts", "online_steps", "online_success_rate", "kl_last", "return_mean")}
        method_report = read_json(self.iter_dir(k) / f"{self.cfg.method}.json") if self.cfg.method in method_keys \
            else None
        if method_report is not None:
            metrics[self.cfg.method] = {key: method_report.get(key) for key in method_keys[self.cfg.method]}
        metrics["timing_s"] = clock.seconds  # this process's wall time per phase (a resumed phase counts 0)
        self._finish(k, "done", metrics)
        report.log_iteration(metrics)
        self.procs.wait_for_everyone()
        return metrics

    def evaluate(self, k: int) -> dict[str, Any]:  # the main process only
        """Roll out pi_k (the final policy) ``eval_rollouts`` times; no ranking, no training."""
        logger.info("=== evaluation of the final policy pi_%d: %d rollouts -> %s", k, self.cfg.eval_rollouts,
                    self.iter_dir(k))
        clock = _PhaseClock()
        with clock("load"):
            policy, pre, post = load_policy(self._policy_path(k), device=self.cfg.device)
        with clock("rollout"):
            records = self._rollouts(k, policy, pre, post, self.cfg.eval_rollouts)
        success = {r.episode: bool(r.success) for r in records}
        buffers = Buffers.from_json(read_json(self.iter_dir(k - 1) / ARTEFACTS["select"]))
        metrics = report.iteration_metrics(k, records, success, None, [], buffers, None)
        metrics["evaluation"] = True
        metrics["timing_s"] = clock.seconds
        self._finish(k, "done", metrics)
        report.log_iteration(metrics)
        return metrics

    def evaluate_base(self, k: int) -> dict[str, Any]:  # the main process only
        """Roll out the starting policy pi_0 on the final evaluation's env seeds (``iter_K/base_rollouts/``), so
        pi_K and pi_0 are compared on the same scenes. pi_0 is deployed plain (its unconditional branch, no
        sampler option: the same policy whatever the method), so every method's ratios share one denominator."""
        path = self.iter_dir(k) / BASE_EVAL
        if path.is_file():
            return read_json(path)
        logger.info("=== the starting policy pi_0 on the final evaluation's %d env seeds -> %s",
                    self.cfg.eval_rollouts, self.iter_dir(k) / "base_rollouts")
        clock = _PhaseClock()
        with clock("load"):
            policy, pre, post = load_policy(self._policy_path(0), device=self.cfg.device, guidance=CFGConfig(scale=0.0),
                                            sampler=SamplerConfig(), condition_path=self.cfg.condition_path,
                                            config=self.cfg.policy)
        with clock("rollout"):
            records = self._rollouts(k, policy, pre, post, self.cfg.eval_rollouts, subdir="base_rollouts")
        success = {r.episode: bool(r.success) for r in records}
        empty = Buffers(preferred_size=self.cfg.buffer_size, negative_size=self.cfg.dpo.negative_buffer_size)
        metrics = report.iteration_metrics(0, records, success, None, [], empty, None)
        metrics.update(evaluation=True, scenes_of_iteration=k, timing_s=clock.seconds)
        atomic_write_json(path, metrics)
        return metrics

    # ---- phases ----------------------------------------------------------------------------

    def _finish(self, k: int, phase: str, artefact: Any) -> None:
        """Write the phase's artefact (atomically: the phase's last act) and note the progress."""
        atomic_write_json(self.iter_dir(k) / ARTEFACTS[phase], artefact)
        self._note(k, phase)

    def _note(self, k: int, phase: str) -> None:
        atomic_write_json(self.state_path, {"iteration": k, "phase": phase,
                                            "start_policy": str(self.cfg.policy.pretrained_path),
                                            "settings": run_settings(self.cfg)})

    def _load(self, k: int):
        first = k == 0  # the starting policy, with --policy.* applied; later ones as saved
        policy, pre, post = load_policy(self._policy_path(k), device=self.cfg.device,
                                        guidance=self._deployed_guidance() if first else None,
                                        sampler=self._deployed_sampler() if first else None,
                                        condition_path=self.cfg.condition_path,
                                        config=self.cfg.policy if first else None)
        return policy, pre, post

    def _train_start(self, k: int, policy, pre, post):
        """The policy iteration k's fine-tune starts from: pi_k (loaded), or pi_0 with --train.init=start."""
        if k > 0 and self.cfg.train.init == "start" and not self.finished(k, "train"):
            return self._load(0)
        return policy, pre, post

    def _reference(self, k: int):
        """The frozen policy --train.reference_weight holds iteration k's fine-tune to (every method): pi_0, or
        pi_k with --train.reference=previous; None when the penalty is off."""
        if self.cfg.train.reference_weight <= 0:
            return None
        reference = self._load(0 if self.cfg.train.reference == "start" else k)[0]
        if reference.config.backbone_type != "diffusion":
            raise ValueError(f"`train.reference_weight` applies to the diffusion backbone, the policy's is "
                             f"{reference.config.backbone_type!r}; set it to 0.")
        return reference.eval().requires_grad_(False)

    def _rollouts(self, k: int, policy, pre, post, n: int, subdir: str = "rollouts") -> list[EpisodeRecord]:
        """N episodes of ``policy`` on iteration k's env seeds into ``iter_k/<subdir>/``; episodes already on
        disk are kept (the phase resumes episode by episode)."""
        cfg, rollout_dir = self.cfg, self.iter_dir(k) / subdir
        if len(set(finished_episodes(rollout_dir)) & set(range(n))) < n:
            _check_features(policy, self.targets[0])
        runner = PolicyRunner(policy, pre, post, self.targets[0].task)
        records = rollout_episodes(self.targets, runner, n, rollout_dir, seed=cfg.seed + 100_000 * k,
                                   max_steps=cfg.max_steps or max_episode_steps(self.targets[0]),
                                   reset_act=runner.reset, progress=cfg.progress, desc=f"iter {k} rollouts",
                                   render=self.preference.wants_video or cfg.record_video,
                                   post_success_steps=cfg.post_success_steps)
        if subdir == "rollouts":
            self._note(k, "rollout")
        return records

    def _rank(self, k: int, records: list[EpisodeRecord], success: dict[int, bool]) -> Ranking:
        if self.finished(k, "rank"):  # never ask twice
            return Ranking.from_json(read_json(self.iter_dir(k) / ARTEFACTS["rank"]))
        summaries = [RolloutSummary(episode=r.episode, success=success[r.episode], metrics=r.metrics,
                                    length=r.length) for r in records]
        ranking = self.preference.rank(k, summaries, self.iter_dir(k))
        ranking.order = validate_ranking(ranking.order, [r.episode for r in records],
                                         what=f"ranking from preference source {self.preference.name!r}")
        self._finish(k, "rank", ranking.to_json())
        return ranking

    def _select(self, k: int, ranking: Ranking, success: dict[int, bool]) -> tuple[list[int], Buffers]:
        d = self.iter_dir(k)
        if self.finished(k, "select"):
            return read_json(d / "selection.json")["preferred"], Buffers.from_json(read_json(d / ARTEFACTS["select"]))
        buffers = Buffers.from_json(read_json(self.iter_dir(k - 1) / ARTEFACTS["select"])) if k > 0 else Buffers(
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
        self._finish(k, "select", buffers.to_json())
        return preferred, buffers

    def _dataset(self, k: int, records, ranking: Ranking, preferred: list[int], success) -> None:
        if self.finished(k, "dataset"):
            return
        target = self.targets[0]
        write_iteration_dataset(records, self.iter_dir(k) / "dataset", repo_id=self.cfg.dataset.repo_id,
                                task=target.task, fps=int(target.fps),
                                rows=episode_rows(records, k, ranking, preferred, success),
                                use_videos=self.cfg.dataset.use_videos)
        self._note(k, "dataset")

    def _weights(self, k: int, policy, pre, buffers: Buffers):
        """Iteration k's learned guidance weights (--weights.learned), fit on pi_k's features of the unconditional
        branch's episodes, D+ and null subsets of D_acc, or read back when fit already; None when off or when a
        buffer is empty (pi_{k+1} then keeps pi_k's weights)."""
        from lerobot_prefpi.steering import weights as where

        cfg, d = self.cfg, self.iter_dir(k)
        if not cfg.weights.learned:
            return None
        if self.finished(k, "weights"):
            data = read_json(d / ARTEFACTS["weights"])
            return None if data.get("skipped") else where.load_weights(d, data)
        if not self.main:
            raise RuntimeError(f"{d}: the main process did not write the guidance weights (weights.json).")
        accepted, preferred = buffers.unconditional(cfg.uncond_window), list(buffers.preferred)
        if not accepted or not preferred:
            logger.warning("iteration %d: no guidance weights fit (accepted %d, preferred %d episodes); pi_%d keeps "
                           "pi_%d's.", k, len(accepted), len(preferred), k + 1, k)
            self._finish(k, "weights", {"skipped": True})
            return None
        features = self._episode_features(policy, pre, buffers)
        selections = {it: read_json(self.iter_dir(it) / "selection.json")
                      for it in sorted({r.iteration for r in buffers.accumulated})}
        ranked = [EpisodeRef(it, e) for it, sel in selections.items() for e in sel["preferred"]]  # every D+_k
        failed = [EpisodeRef(it, e) for it, sel in selections.items()
                  for e in finished_episodes(self.iter_dir(it) / "rollouts") if e not in set(sel["successful"])]
        first = next((j for j in range(k) if self.finished(j, "weights")
                      and not read_json(self.iter_dir(j) / ARTEFACTS["weights"]).get("skipped")), None)
        regions = None if first is None else where.load_weights(self.iter_dir(first),
                                                                 read_json(self.iter_dir(first) / ARTEFACTS["weights"]))
        module, report = where.fit_iteration_weights(features, accepted, preferred, buffers.accumulated, cfg.weights,
                                                     seed=cfg.weights.seed + k, ranked=ranked, failed=failed,
                                                     regions_from=regions,
                                                     action_dim=int(policy.config.output_features["action"].shape[0]))
        logger.info("iteration %d: guidance weights: mean m over D+ frames %s, over the others' %s", k,
                    report["mean_weight_preferred"], report["mean_weight_others"])
        where.save_weights(module, report, d)
        self._note(k, "weights")
        return module

    def _reward_model(self, k: int, policy, pre) -> dict | None:
        """--reward_model.fit: the Bradley–Terry reward model after iteration k's ranking (warm-started from iteration
        k-1's, refit on every iteration's labels so far, on pi_k's observation features); its report, or None when
        off. Read back when fit already."""
        from lerobot_prefpi.steering import reward_model as rm
        from lerobot_prefpi.steering.weights import EpisodeFeatures

        cfg, d = self.cfg, self.iter_dir(k)
        if not cfg.reward_model.fit:
            return None
        if self.finished(k, "reward"):
            return read_json(d / ARTEFACTS["reward"])
        labels, dirs = [], {}
        for j in range(k + 1):
            dirs[j] = self.iter_dir(j) / "rollouts"
            order = Ranking.from_json(read_json(self.iter_dir(j) / ARTEFACTS["rank"])).order
            successful = read_json(self.iter_dir(j) / "selection.json")["successful"]
            held = rm.split_held_out(order, cfg.reward_model.held_out, seed=cfg.reward_model.seed + j)
            labels.append(rm.IterationLabels(j, order, list(successful), held))
        frames = rm.rollout_inputs(EpisodeFeatures(policy, pre, dirs),
                                   [EpisodeRef(lab.iteration, e) for lab in labels for e in lab.order])
        previous = rm.load_reward_model(self.iter_dir(k - 1)) if k > 0 and self.finished(k - 1, "reward") else None
        model, report = rm.fit_iteration_reward_model(frames, labels, cfg.reward_model, seed=cfg.reward_model.seed + k,
                                                      previous=previous)
        before = f"; iteration {k - 1}'s model on this iteration's pairs: {report['next_accuracy']}" if k else ""
        logger.info("iteration %d: reward model: pairwise accuracy %s on held-out rollouts (%d pairs), fit on %d "
                    "pairs%s", k, report["held_out_accuracy"], report["pairs_held_out"], report["pairs_fit"], before)
        rm.save_reward_model(model, report, d)
        self._note(k, "reward")
        return report

    def _episode_features(self, policy, pre, buffers: Buffers):
        from lerobot_prefpi.steering.weights import EpisodeFeatures

        return EpisodeFeatures(policy, pre, {it: self.iter_dir(it) / "rollouts" for it in buffers.iterations()})

    def _held_weights(self, policy, pre, buffers: Buffers, weights):
        """--train.reference_learned: each training frame's reference-penalty weight, 1 - max_d m(s, d)."""
        if weights is None or not self.cfg.train.reference_learned:
            return None
        from lerobot_prefpi.steering.weights import frame_weights

        episodes = sorted({*buffers.unconditional(self.cfg.uncond_window), *buffers.preferred})
        m = frame_weights(weights, self._episode_features(policy, pre, buffers), episodes)
        return {r: 1.0 - v.max(dim=-1).values for r, v in m.items()}

    def _train(self, k: int, policy, pre, post, buffers: Buffers, weights=None) -> TrainResult | None:
        d, cfg = self.iter_dir(k), self.cfg
        if self.finished(k, "train"):
            return TrainResult.from_json(read_json(d / ARTEFACTS["train"]))
        if not buffers.accumulated and not buffers.preferred:
            logger.warning("iteration %d: D_acc and D+ are empty; pi_{k+1} = pi_k (checkpoint copied).", k)
            result = None
        elif cfg.method == "dsrl":
            result = self._dsrl(k, policy, pre)
        elif cfg.method == "fdpp":
            result = self._fdpp(k, policy, pre, post)
        else:
            held = self._held_weights(policy, pre, buffers, weights)
            result = finetune_method(cfg.method, policy, pre, {it: self.iter_dir(it) / "dataset" for it in
                                                              buffers.iterations()}, buffers, cfg,
                                     desc=f"iter {k} {cfg.method}", reference=self._reference(k), held_weights=held)
        if result is not None:
            set_guidance(policy, self._deployed_guidance())  # pi_{k+1}'s (baselines: the uncond branch)
            set_sampler(policy, self._deployed_sampler())
            if cfg.action_margin is not None and self.main:
                self._widen_action_bounds(k, policy, pre, buffers)
        if weights is not None:
            policy.set_guidance_weights(weights)  # pi_{k+1} samples with iteration k's m(s, d)
        if self.main:
            save_checkpoint(policy, pre, post, d / "pretrained_model")
            self._finish(k, "train", TrainResult.to_json(result))
        self.procs.wait_for_everyone()  # the others load pi_{k+1} next
        return result

    def _dsrl(self, k: int, policy, pre) -> TrainResult | None:
        """--method=dsrl: pi_{k+1} = the starting policy's weights with a noise actor trained (DSRL-NA,
        ``steering/dsrl.py``) on every iteration's rollouts so far, their rewards from iteration k's reward model;
        warm-started from pi_k's actor. ``iter_k/dsrl.json`` reports the fit (written before the checkpoint). The main
        process trains alone (the others wait)."""
        if not self.main:
            return None
        from lerobot_prefpi.steering import dsrl
        from lerobot_prefpi.steering.reward_model import load_reward_model
        from lerobot_prefpi.steering.weights import EpisodeFeatures

        cfg = self.cfg
        reward = load_reward_model(self.iter_dir(k))
        dirs = {j: self.iter_dir(j) / "rollouts" for j in range(k + 1)}
        refs = [EpisodeRef(j, e) for j in dirs for e in finished_episodes(dirs[j])]
        features = EpisodeFeatures(policy, pre, dirs)
        transitions, scale = dsrl.episode_transitions(policy, features, reward, refs, cfg.dsrl)
        previous = policy.backbone.diffusion.noise_actor
        actor, report, losses = dsrl.train_noise_actor(policy, transitions, cfg.dsrl, seed=cfg.dsrl.seed + k,
                                                       actor=previous, progress=cfg.progress,
                                                       reward_of=dsrl.chunk_reward(reward, scale))
        report.update(episodes=len(refs), reward_scale=round(scale, 6), warm_started=previous is not None)
        logger.info("iteration %d: dsrl: %d transitions from %d rollouts; the reward model's reward of the actor's "
                    "chunks %s, of N(0, I)'s %s (at the rollouts' states, unit spread)", k, report["transitions"],
                    len(refs), report.get("reward_actor"), report.get("reward_base"))
        atomic_write_json(self.iter_dir(k) / dsrl.REPORT_FILE, report)
        policy.set_noise_actor(actor)
        return TrainResult(steps=cfg.dsrl.steps, losses=losses)

    def _fdpp(self, k: int, policy, pre, post) -> TrainResult | None:
        """--method=fdpp: ``fdpp.online_rollouts`` unlabelled rollouts of pi_k with DPPO's stochastic chain recorded
        (``iter_k/online_rollouts/``; rolled out again if the phase is resumed: the chains live in memory), their
        rewards from iteration k's reward model, then DPPO with FDPP's KL to pi_0 on pi_k in place
        (``steering/fdpp.py``).
        ``iter_k/fdpp.json`` reports the online rollouts and the update. The main process trains alone."""
        if not self.main:
            return None
        import shutil

        from lerobot_prefpi.steering import fdpp
        from lerobot_prefpi.steering.reward_model import frame_rewards, load_reward_model
        from lerobot_prefpi.steering.weights import EpisodeFeatures

        cfg, d = self.cfg, self.iter_dir(k)
        settings = cfg.fdpp
        reward = load_reward_model(d)
        online = d / fdpp.ONLINE_DIR
        shutil.rmtree(online, ignore_errors=True)
        policy.eval()
        runner = PolicyRunner(policy, pre, post, self.targets[0].task)
        with fdpp.recording_chains(policy, settings.exploration_std) as recorder:
            def reset() -> None:
                runner.reset()
                recorder.new_batch()

            records = rollout_episodes(self.targets, runner, settings.online_rollouts, online,
                                       seed=cfg.seed + 100_000 * k + fdpp.ONLINE_SEED_OFFSET,
                                       max_steps=cfg.max_steps or max_episode_steps(self.targets[0]), reset_act=reset,
                                       progress=cfg.progress, desc=f"iter {k} fdpp online rollouts",
                                       post_success_steps=cfg.post_success_steps)
        features = EpisodeFeatures(policy, pre, {fdpp.ONLINE: online})
        n, width = policy.config.backbone.n_action_steps, len(self.targets)
        refs = [EpisodeRef(fdpp.ONLINE, rec.episode) for rec in records]
        rewards, scale = frame_rewards(reward, features, refs)  # unit spread, as DSRL's
        parts = [fdpp.episode_decisions(features(ref)[0], rewards[ref], recorder.batches[ref.episode // width],
                                        ref.episode % width, n, settings.discount, ref.episode) for ref in refs]
        base = self._load(0)[0].eval().requires_grad_(False)
        report, losses = fdpp.fdpp_update(policy, base, fdpp.cat_decisions(parts), settings, seed=settings.seed + k,
                                          progress=cfg.progress)
        report.update(online_rollouts=len(records), online_steps=int(sum(r.length for r in records)),
                      reward_scale=round(scale, 6),
                      online_success_rate=float(np.mean([bool(r.success) for r in records])))
        logger.info("iteration %d: fdpp: %d online rollouts (%d steps, %.0f%% successful), %d PPO minibatches, KL to "
                    "pi_0 %s", k, len(records), report["online_steps"], 100 * report["online_success_rate"],
                    report["minibatches"], report["kl_last"])
        atomic_write_json(d / fdpp.REPORT_FILE, report)
        return TrainResult(steps=len(losses), losses=losses)

    def _push(self, k: int) -> None:
        cfg, d = self.cfg, self.iter_dir(k)
        if self.finished(k, "push"):
            return
        pushed: dict[str, str] = {}
        if cfg.dataset.push_to_hub:
            try:
                pushed["dataset"] = push_iteration(d / "dataset", cfg.dataset.repo_id, k,
                                                   private=cfg.dataset.private)
                if cfg.dataset.push_checkpoints:
                    _push_checkpoint(d / "pretrained_model", f"{cfg.dataset.repo_id}-policy", k, cfg.dataset.private)
                    pushed["checkpoint"] = f"{cfg.dataset.repo_id}-policy"
            except Exception as e:
                if isinstance(e, (KeyboardInterrupt, SystemExit)):
                    raise
                raise PushError(
                    f"pushing iteration {k} to the Hub ({cfg.dataset.repo_id}) failed: {type(e).__name__}: {e}. "
                    f"Nothing local is lost: {d} holds the rollouts, the ranking, the dataset and the checkpoint. "
                    "Rerun the same command with --resume=true to push what is missing (nothing is rolled out or "
                    "ranked again)."
                ) from e
        self._finish(k, "push", pushed)

    def _widen_action_bounds(self, k: int, policy, pre, buffers: Buffers) -> None:
        """pi_{k+1} may sample ``action_margin`` beyond the furthest action of any successful rollout."""
        from lerobot_prefpi.steering.action_range import normalized_actions, widened_bounds

        backbone = policy.config.backbone
        if policy.config.is_flow or not backbone.clip_sample or not buffers.accumulated:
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

    def _deployed_sampler(self) -> SamplerConfig:
        """PrefPI deploys --sampler; the baselines sample as LeRobot does."""
        return self.cfg.sampler if self.cfg.method == "prefpi" else SamplerConfig()

    def _record_config(self) -> None:
        """``output_dir/config.json``: the run's whole configuration, as draccus encodes it (the recipe file and the
        command line's changes together). A resumed run adds the configuration it resumed with as
        ``config_resumed.json``."""
        import draccus

        name = "config_resumed.json" if (self.out / "config.json").is_file() else "config.json"
        atomic_write_json(self.out / name, json.loads(json.dumps(draccus.encode(self.cfg), default=str)))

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
        before, now = st.get("settings") or {}, run_settings(self.cfg)
        changed = changed_settings(before, now, self.cfg)
        if changed:
            detail = "; ".join(f"{k}: was {'not recorded (its default)' if a is _UNRECORDED else json.dumps(a)}, "
                               f"now {'removed (this version has no such setting)' if b is _GONE else json.dumps(b)}"
                               for k, (a, b) in changed.items())
            raise ValueError(
                f"--resume: {self.out} was started with other settings ({detail}). Resume with the same settings, "
                "or start a new --output_dir."
            )
        logger.info("resuming %s at iteration %d after phase %s", self.out, st["iteration"], st["phase"])


# SteerConfig fields that shape what a run collects and trains: a resumed run must keep them
# (--iterations may grow, --eval_rollouts, --eval_base, --dataset.*, --device, --progress and --n_envs may change)
_RUN_SETTINGS = ("method", "rollouts", "top_fraction", "buffer_size", "uncond_ratio", "mix", "uncond_window", "seed",
                 "post_success_steps", "max_steps", "condition_path", "action_margin", "preference", "guidance",
                 "sampler", "env", "gym", "robot", "dpo", "weights", "reward_model", "dsrl", "fdpp")
_TRAIN_SETTINGS = ("steps", "batch_size", "lr", "betas", "eps", "weight_decay", "warmup_steps", "grad_clip_norm",
                   "seed", "ema_decay", "reference_weight", "reference", "init", "reference_cond_weight",
                   "reference_learned")
# settings (and guidance fields) an older version had and this one removed, with the default they had there: a
# run's state that records one of them at that default resumes as without it (SteerConfig's own: REMOVED_RUN_SETTINGS)
_REMOVED = ((TrainSettings, REMOVED_TRAIN_SETTINGS), (CFGConfig, REMOVED_GUIDANCE_FIELDS))


_UNRECORDED = object()  # a setting the run's state does not record (started by an older version)
_GONE = object()  # a setting the run's state records and this version removed


def changed_settings(before: dict[str, Any], now: dict[str, Any], cfg: SteerConfig) -> dict[str, tuple]:
    """The settings a resume may not change, ``{key: (was, now)}``. A setting (or a field of one, e.g. a
    guidance option) that a later version of the package added counts as unchanged at its default, so a
    run started before an upgrade still resumes; set to anything else it is a change. One that a later
    version removed (``REMOVED_RUN_SETTINGS``, ``_REMOVED``) counts as unchanged where the state records it at its
    old default. One that moved (``MOVED_GUIDANCE_FIELDS``) is compared where it is now."""
    before = move_guidance_fields(before)
    changed = {}
    for key in sorted(set(before) | set(now)):
        owner, name = (cfg.train, key[len("train."):]) if key.startswith("train.") else (cfg, key)
        if key not in now:  # recorded, and this version has no such setting
            removed = (_removed_at_default(owner, name, before[key]) if owner is cfg.train
                       else name in REMOVED_RUN_SETTINGS and before[key] == REMOVED_RUN_SETTINGS[name])
            if before[key] is not None and not removed:
                changed[key] = (before[key], _GONE)
        elif key not in before:
            if now[key] != _encoded_default(owner, name):
                changed[key] = (_UNRECORDED, now[key])
        elif _differs(before[key], now.get(key), getattr(owner, name, None)):
            changed[key] = (before[key], now.get(key))
    return changed


def _differs(was: Any, cur: Any, obj: Any) -> bool:
    if was == cur:
        return False
    if not (isinstance(was, dict) and isinstance(cur, dict) and dataclasses.is_dataclass(obj)):
        return True
    for key in set(was) | set(cur):
        if key not in cur:
            if _removed_at_default(obj, key, was[key]):
                continue  # a field this version removed, recorded at the default it had
            return True  # a field the run had and this version does not
        if key not in was:
            if cur[key] != _encoded_default(obj, key) or _beyond_a_base(obj, key, was):
                return True
        elif _differs(was[key], cur[key], getattr(obj, key, None)):
            return True
    return False


def _removed_at_default(owner: Any, name: str, was: Any) -> bool:
    """Whether ``name`` is a field of ``owner``'s type that this version removed, and ``was`` its old default."""
    for cls, removed in _REMOVED:
        if isinstance(owner, cls) and name in removed:
            return was == json.loads(json.dumps(removed[name]))
    return False


def _beyond_a_base(obj: Any, key: str, was: dict) -> bool:
    """Whether ``key`` belongs to a subclass of a dataclass base that holds all of ``was``: then ``was`` may
    have been that base (another choice type, e.g. guidance ``cfg`` where ``obj`` is ``apg``), not an
    older version of ``obj``'s own type."""
    for base in type(obj).__mro__[1:]:
        if dataclasses.is_dataclass(base):
            names = {f.name for f in dataclasses.fields(base)}
            if set(was) <= names and key not in names:
                return True
    return False


def _encoded_default(owner: Any, name: str) -> Any:
    """The JSON-encoded default of dataclass ``owner``'s field ``name``; a sentinel if it has none."""
    import draccus

    fields = dataclasses.fields(owner) if dataclasses.is_dataclass(owner) else ()
    field = next((f for f in fields if f.name == name), None)
    if field is None or (field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING):
        return object()
    value = field.default if field.default is not dataclasses.MISSING else field.default_factory()
    return json.loads(json.dumps(draccus.encode(value), default=str))


def run_settings(cfg: SteerConfig) -> dict[str, Any]:
    """The settings a resumed run must keep, JSON-encoded (draccus, as on the command line)."""
    import draccus

    out = {name: draccus.encode(getattr(cfg, name)) for name in _RUN_SETTINGS}
    out.update({f"train.{name}": draccus.encode(getattr(cfg.train, name)) for name in _TRAIN_SETTINGS})
    return json.loads(json.dumps(out, default=str))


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


def _push_checkpoint(path: Path, repo_id: str, k: int, private: bool | None) -> None:
    from huggingface_hub import HfApi

    from lerobot_prefpi.steering.datasets import branch_name, with_hub_retries

    api = HfApi()

    def push() -> None:
        api.create_repo(repo_id, repo_type="model", exist_ok=True, private=private)
        api.create_branch(repo_id, branch=branch_name(k), repo_type="model", exist_ok=True)
        api.upload_folder(repo_id=repo_id, folder_path=str(path), repo_type="model", revision=branch_name(k),
                          commit_message=f"PrefPI iteration {k} checkpoint")

    with_hub_retries(push, what=f"push of {path} to {repo_id}@{branch_name(k)}")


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
