"""The fault matrix against the real CLI (slow tier): ``lerobot-prefpi-steer``'s main in a subprocess
on tiny sizes, killed with SIGKILL at random moments (several seeds of the moment), then resumed
with ``--resume=true`` until it completes. After every run:

- it completed; every episode of every iteration is in its dataset exactly once;
- each ranking was handed to the driver from the person's file, and never while the iteration's
  ranking.json already existed (a ranking is never asked for twice);
- the checkpoints load; no temp file or torn artefact is left;
- episodes rolled out before the first kill equal those of an unfaulted run with the same seeds
  (metrics and trajectories: the env seeds and the policy's sampling noise are fixed per batch).

Rankings appear the way a person's would: iteration 1's only after the driver has waited for it a
while, so kills land in the ranking wait too. ``FAULT_MATRIX_SEEDS`` (default 3) sets the number of
kill schedules; each run's kills (time, the phase state.json showed) go to ``fault_matrix.json``
for docs/reliability.md.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from helpers import widowx_base_policy

pytestmark = pytest.mark.slow

N, K = 4, 2
ORDERS = {0: [3, 1, 0, 2], 1: [2, 0, 3, 1]}
MARKS = {"3": True, "1": True, "0": True}  # the tiny random policy never succeeds on its own
PLUGIN = Path(__file__).parent / "fault_plugin"
SEEDS = int(os.environ.get("FAULT_MATRIX_SEEDS", "3"))


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    return widowx_base_policy(tmp_path_factory.mktemp("matrix"))


# the methods that learn from the reward model, at tiny sizes (the base's sampler made DDIM, which they need)
REWARD_METHODS = {
    "dsrl": ["--method=dsrl", "--dsrl.steps=30", "--dsrl.batch_size=16", "--dsrl.hidden_dim=16",
             "--dsrl.pool_noises=2", "--dsrl.target_refresh=10"],
    "fdpp": ["--method=fdpp", "--fdpp.online_rollouts=3", "--fdpp.epochs=1", "--fdpp.batch_size=64",
             "--fdpp.value_steps=10"],
}
REWARD_ARGS = ["--policy.noise_scheduler_type=DDIM", "--reward_model.fit=true", "--reward_model.steps=20"]


def driver(base: Path, out: Path, rankings: Path, resume: bool, extra: tuple[str, ...] = ()) -> subprocess.Popen:
    args = [f"--policy.path={base}", "--env.type=prefpi_widowx", "--env.obs_type=state", "--env.episode_length=20",
            "--preference.type=counting_file", f"--preference.path={rankings}/iter_{{iteration:03d}}.json",
            "--preference.wait_s=600", f"--iterations={K}", f"--rollouts={N}", "--n_envs=2", "--train.steps=40",
            "--train.batch_size=4", "--progress=false", f"--output_dir={out}", f"--resume={str(resume).lower()}",
            *extra]
    code = ("import sys, prefpi_counting; from lerobot_prefpi.scripts.steer import main; "
            f"sys.argv = ['lerobot-prefpi-steer', *{args!r}]; main()")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(PLUGIN), os.environ.get("PYTHONPATH", "")]),
           "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    return subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def person(rankings: Path, out: Path, waited: dict) -> None:
    """Write a ranking file the way a person would: iteration 0's at once, iteration 1's after the
    driver has waited 2 s for it (all its rollouts on disk, no ranking.json yet)."""
    rankings.mkdir(exist_ok=True)
    for k in range(K):
        f = rankings / f"iter_{k:03d}.json"
        if f.exists():
            continue
        rollouts = out / f"iter_{k:03d}" / "rollouts"
        ready = k == 0 or (len(list(rollouts.glob("ep_*.json"))) == N
                           and not (rollouts.parent / "ranking.json").exists())
        if not ready:
            return
        waited.setdefault(k, time.monotonic())
        if k == 0 or time.monotonic() - waited[k] >= 2.0:
            tmp = f.with_suffix(".tmp")
            tmp.write_text(json.dumps({"order": ORDERS[k], "success_overrides": MARKS}))
            os.replace(tmp, f)


def run_to_completion(base, out, rankings, kill_times: list[float], extra: tuple[str, ...] = ()
                      ) -> tuple[list[dict], dict]:
    """Run, SIGKILL after each of ``kill_times`` [s] of that attempt, resume; returns the kills and
    the episodes on disk at the first kill (their metrics)."""
    kills, waited, attempt, before_first_kill = [], {}, 0, {}
    while True:
        proc = driver(base, out, rankings, resume=attempt > 0, extra=extra)
        t0 = time.monotonic()
        deadline = kill_times[attempt] if attempt < len(kill_times) else None
        while proc.poll() is None:
            person(rankings, out, waited)
            if deadline is not None and time.monotonic() - t0 >= deadline:
                state = json.loads((out / "state.json").read_text()) if (out / "state.json").is_file() else {}
                proc.send_signal(signal.SIGKILL)
                proc.wait()
                if not kills:
                    before_first_kill = episode_metrics(out)
                kills.append({"after_s": round(deadline, 2), "iteration": state.get("iteration"),
                              "last_phase": state.get("phase")})
                break
            time.sleep(0.1)
        else:
            output = proc.stdout.read()
            assert proc.returncode == 0, f"attempt {attempt} failed ({proc.returncode}):\n{output[-4000:]}"
            return kills, before_first_kill
        attempt += 1
        assert attempt < 20, "no progress"


def episode_metrics(out: Path, iterations=range(K), rollouts: str = "rollouts") -> dict[tuple[int, int], dict]:
    """(iteration, episode) -> its metrics and a digest of its trajectory (cube and gripper positions)."""
    result = {}
    for k in iterations:
        for p in sorted((out / f"iter_{k:03d}" / rollouts).glob("ep_*.json")):
            info = json.loads(p.read_text())
            digest = hashlib.sha256(json.dumps(info["trajectory"], sort_keys=True).encode()).hexdigest()[:16]
            result[(k, int(p.stem.split("_")[1]))] = {**info["metrics"], "trajectory_sha256": digest}
    return result


def replay(out: Path, iterations: list[int]) -> dict[tuple[int, int], dict]:
    """Iteration k's N episodes rolled out again from the run's own pi_k (iter_{k-1}/pretrained_model)
    with the driver's seeds and settings, into a scratch dir: what its rollouts must have been."""
    from lerobot_prefpi.envs.widowx.env_config import WidowXEnvConfig
    from lerobot_prefpi.steering.checkpoints import load_policy
    from lerobot_prefpi.steering.rollout import PolicyRunner, rollout_episodes
    from lerobot_prefpi.steering.targets import make_target, max_episode_steps

    settings = json.loads((out / "state.json").read_text())["settings"]
    result = {}
    for k in iterations:
        policy, pre, post = load_policy(out / f"iter_{k - 1:03d}" / "pretrained_model", device="cpu")
        targets = [make_target(WidowXEnvConfig(obs_type="state", episode_length=20, terminate_on_success=False))
                   for _ in range(2)]
        try:
            runner = PolicyRunner(policy, pre, post, targets[0].task)
            scratch = out.parent / f"{out.name}_replay" / f"iter_{k:03d}"
            rollout_episodes(targets, runner, N, scratch, seed=settings["seed"] + 100_000 * k,
                             max_steps=max_episode_steps(targets[0]), reset_act=runner.reset, progress=False,
                             post_success_steps=settings["post_success_steps"])
        finally:
            for t in targets:
                t.close()
        for e, m in episode_metrics(scratch.parent, iterations=[k], rollouts="").items():
            result[e] = m
    return result


def check_run(out: Path, rankings: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_prefpi.steering.checkpoints import load_policy

    for k in range(K):
        d = out / f"iter_{k:03d}"
        ds = LeRobotDataset("local/x", root=d / "dataset")
        assert ds.num_episodes == N and sorted(ds.meta.episodes["episode_index"]) == list(range(N))
        assert sorted(ds.meta.episodes["prefpi/rank"]) == list(range(N))
        assert json.loads((d / "ranking.json").read_text())["order"] == ORDERS[k]
        assert sorted(p.name for p in (d / "rollouts").glob("ep_*.npz")) == [f"ep_{i:04d}.npz" for i in range(N)]
        assert not list(d.rglob(".*.tmp")) and not list(d.glob(".*.tmp")), list(d.rglob(".*tmp*"))
        load_policy(d / "pretrained_model")
    served = [json.loads(line) for line in (rankings / "served.jsonl").read_text().splitlines()]
    assert not [s for s in served if s["ranking_json_existed"]], served  # never asked again once stored
    assert sorted({s["iteration"] for s in served}) == list(range(K))


def test_sigkill_at_random_moments_then_resume(base, tmp_path):
    reference = tmp_path / "reference"
    t0 = time.monotonic()
    run_to_completion(base, reference, tmp_path / "reference_rankings", [])
    duration = time.monotonic() - t0  # one unfaulted run, start-up included
    check_run(reference, tmp_path / "reference_rankings")
    expected = episode_metrics(reference)
    report = []
    for seed in range(SEEDS):
        rng = random.Random(seed)
        # kill moments anywhere in an attempt (start-up, the imports, included); the first one
        # late enough that episodes are on disk
        fractions = [rng.uniform(0.45, 0.9), rng.uniform(0.2, 0.6), rng.uniform(0.2, 0.6)]
        kill_times = [f * duration for f in fractions]
        for retry in range(4):
            out, rankings = tmp_path / f"run_{seed}_{retry}", tmp_path / f"rankings_{seed}_{retry}"
            t_attempt = time.monotonic()
            kills, before = run_to_completion(base, out, rankings, kill_times)
            if kills and before:
                break
            # the run's speed differs from the reference's on a busy machine. It finished before its first
            # kill: that attempt was an unfaulted run, so its own time is the schedule's new scale (the
            # machine may have got several times faster). Killed before any episode was on disk: later.
            if not kills:
                kill_times = [f * (time.monotonic() - t_attempt) for f in fractions]
            else:
                kill_times = [1.3 * t for t in kill_times]
        assert kills and before, f"seed {seed}: no attempt was killed with episodes on disk"
        check_run(out, rankings)
        # what the first process rolled out before it was killed is the unfaulted run's, exactly
        # (iteration 0: the starting policy's, so the unfaulted run's exactly; later iterations: their
        # policy is the run's own fine-tune, which is not bitwise the same across processes on this
        # CPU, so they are replayed with that run's checkpoint)
        replayed = replay(out, sorted({k for k, _ in before if k > 0}))
        want = {key: (expected if key[0] == 0 else replayed)[key] for key in before}
        differ = {key: {f: (want[key].get(f), v) for f, v in m.items() if want[key].get(f) != v}
                  for key, m in before.items() if want[key] != m}
        assert not differ, (seed, kills, differ)
        report.append({"seed": seed, "kills": kills, "episodes_before_first_kill": len(before), "retries": retry})
    out_file = Path(os.environ.get("FAULT_MATRIX_REPORT", tmp_path / "fault_matrix.json"))
    out_file.write_text(json.dumps(report, indent=2))
    print(json.dumps({"reference_run_s": round(duration, 1), "runs": report}))
    assert all(r["kills"] for r in report)  # every schedule killed the driver at least once


@pytest.mark.parametrize("method", sorted(REWARD_METHODS))
def test_the_reward_model_methods_survive_sigkill_then_resume(base, tmp_path, method):
    """DSRL and FDPP (their reward model, the noise actor's training, FDPP's online rollouts and update): killed at
    random moments and resumed, the run completes with every artefact sound, the rankings never asked twice, and each
    iteration's method report written."""
    extra = (*REWARD_ARGS, *REWARD_METHODS[method])
    t0 = time.monotonic()
    run_to_completion(base, tmp_path / "reference", tmp_path / "reference_rankings", [], extra)
    duration = time.monotonic() - t0
    rng = random.Random(7)
    kill_times = [f * duration for f in (rng.uniform(0.45, 0.9), rng.uniform(0.2, 0.6))]
    for retry in range(4):
        out, rankings = tmp_path / f"run_{retry}", tmp_path / f"rankings_{retry}"
        kills, before = run_to_completion(base, out, rankings, kill_times, extra)
        if kills:
            break
        kill_times = [0.5 * t for t in kill_times]  # finished before the first kill: the machine got faster
    assert kills, "no attempt was killed"
    check_run(out, rankings)
    for k in range(K):
        d = out / f"iter_{k:03d}"
        assert json.loads((d / f"{method}.json").read_text())
        assert json.loads((d / "reward_model.json").read_text())["iterations"] == list(range(k + 1))
