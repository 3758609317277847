"""The steering driver end to end on the WidowX sim (tiny policy, few rollouts, few steps),
resume after an injected crash in each phase, and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

import lerobot_prefpi  # noqa: F401
from helpers import run_cli, widowx_base_policy
from lerobot_prefpi.steering import loop as loop_mod
from lerobot_prefpi.steering.config import SteerConfig
from lerobot_prefpi.steering.loop import SteeringRun
from lerobot_prefpi.steering.preferences import FileSource
from lerobot_prefpi.steering.targets import make_targets

N, K, STEPS = 4, 2, 2


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    return widowx_base_policy(tmp_path_factory.mktemp("widowx"))


def rankings_dir(tmp: Path) -> Path:
    """Rankings 'made elsewhere': best-first order and a person's success marks (the tiny random
    policy never succeeds on its own, so the marks give the buffers something to hold)."""
    d = tmp / "rankings"
    d.mkdir(exist_ok=True)
    for k in range(K):
        (d / f"iter_{k:03d}.json").write_text(json.dumps({
            "order": [3, 1, 0, 2], "success_overrides": {"3": True, "1": True, "0": True}}))
    return d


class CountingSource(FileSource):
    def __init__(self, path):
        super().__init__(path)
        self.calls = 0

    def rank(self, *a, **kw):
        self.calls += 1
        return super().rank(*a, **kw)


def make_cfg(base: Path, out: Path, resume=False, **kw) -> SteerConfig:
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.configs import EnvConfig

    policy = PreTrainedConfig.from_pretrained(base)
    policy.pretrained_path = base
    env = EnvConfig.get_choice_class("prefpi_widowx")(obs_type="state", episode_length=20)
    cfg = SteerConfig(policy=policy, env=env, iterations=K, rollouts=N, n_envs=2, output_dir=out, resume=resume,
                      progress=False, **kw)
    cfg.train.steps, cfg.train.batch_size = STEPS, 4
    return cfg


def run(cfg, source):
    targets = make_targets(cfg)
    try:
        return SteeringRun(cfg, targets, source).run()
    finally:
        for t in targets:
            t.close()


def check_artefacts(out: Path, k_total=K):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    for k in range(k_total):
        d = out / f"iter_{k:03d}"
        ds = LeRobotDataset("local/x", root=d / "dataset")
        assert ds.num_episodes == N
        eps = ds.meta.episodes
        assert sorted(eps["prefpi/rank"]) == list(range(N))
        assert list(eps["prefpi/iteration"]) == [k] * N
        # top 40% of the 3 successful = ceil(1.2) = 2: episodes 3 and 1 (ranking order)
        assert [int(e) for e, p in zip(eps["episode_index"], eps["prefpi/preferred"], strict=True) if p] == [1, 3]
        assert "prefpi/max_height_grasped" in eps.column_names and "prefpi/success" in eps.column_names
        assert (d / "pretrained_model" / "model.safetensors").is_file()
        assert (d / "pretrained_model" / "policy_preprocessor.json").is_file()
        m = json.loads((d / "metrics.json").read_text())
        assert m["buffers"] == {"accumulated": 3 * (k + 1), "preferred": 2 * (k + 1)}
        assert m["train"]["steps"] == STEPS
        cfg = json.loads((d / "pretrained_model" / "config.json").read_text())
        assert cfg["type"] == "prefpi" and cfg["guidance"]["scale"] == 5.0
    assert (out / "learning_curve.png").stat().st_size > 1000
    assert (out / "trajectories.png").stat().st_size > 1000
    assert json.loads((out / "state.json").read_text())["phase"] == "done"


def test_end_to_end_artefacts(base, tmp_path):
    src = CountingSource(str(rankings_dir(tmp_path) / "iter_{iteration:03d}.json"))
    out = tmp_path / "run"
    history = run(make_cfg(base, out), src)
    assert len(history) == K and src.calls == K
    check_artefacts(out)
    # The trained checkpoint is a prefpi policy LeRobot loads.
    from lerobot_prefpi.steering.checkpoints import load_policy

    policy, pre, post = load_policy(out / "iter_001" / "pretrained_model")
    assert policy.config.backbone_type == "diffusion"
    # A second run into the same dir without --resume is refused, nothing touched.
    with pytest.raises(FileExistsError, match="resume"):
        run(make_cfg(base, out), src)


class Crash(RuntimeError):
    pass


def _crash_once(monkeypatch, module, name, after_calls=0):
    real = getattr(module, name)
    state = {"n": 0}

    def wrapper(*a, **kw):
        state["n"] += 1
        if state["n"] > after_calls and not state.get("crashed"):
            state["crashed"] = True
            raise Crash(f"injected crash in {name}")
        return real(*a, **kw)

    monkeypatch.setattr(module, name, wrapper)


@pytest.mark.parametrize("phase", ["rollout", "rank", "select", "dataset", "train", "push"])
def test_resume_after_crash_in_each_phase(base, tmp_path, monkeypatch, phase):
    src = CountingSource(str(rankings_dir(tmp_path) / "iter_{iteration:03d}.json"))
    out = tmp_path / "run"
    cfg = make_cfg(base, out)
    with monkeypatch.context() as m:
        if phase == "rollout":  # mid-rollouts of iteration 1: after the first batch of 2 episodes
            import lerobot_prefpi.steering.rollout as ro
            _crash_once(m, ro, "_save_episode", after_calls=N + 2)
        elif phase == "rank":  # after the ranking is written, before selection
            _crash_once(m, SteeringRun, "_select", after_calls=1)
        elif phase == "select":
            _crash_once(m, loop_mod, "episode_rows", after_calls=1)
        elif phase == "dataset":  # while writing iteration 1's dataset
            import lerobot_prefpi.steering.datasets as dsm
            _crash_once(m, dsm, "write_episode_columns", after_calls=1)
        elif phase == "train":
            _crash_once(m, loop_mod, "finetune_method", after_calls=1)
        elif phase == "push":  # a push that dies: dataset push after training of iteration 1
            _crash_once(m, loop_mod, "report", after_calls=0) if False else _crash_once(
                m, loop_mod.report, "iteration_metrics", after_calls=1)
        with pytest.raises(Crash):
            run(cfg, src)
    calls_before = src.calls
    run(make_cfg(base, out, resume=True), src)
    check_artefacts(out)
    # Never asked twice for the same iteration's ranking.
    assert src.calls == K, (phase, calls_before, src.calls)
    rollouts = sorted(p.name for p in (out / "iter_001" / "rollouts").glob("ep_*.npz"))
    assert rollouts == [f"ep_{i:04d}.npz" for i in range(N)]


def test_final_evaluation_rollouts_and_resume(base, tmp_path, monkeypatch):
    """--eval_rollouts: pi_K rolled out into iter_K/ (no ranking, no training), resumable."""
    import lerobot_prefpi.steering.rollout as ro

    src = CountingSource(str(rankings_dir(tmp_path) / "iter_{iteration:03d}.json"))
    out = tmp_path / "run"
    cfg = make_cfg(base, out, eval_rollouts=3)
    cfg.iterations = 1
    with monkeypatch.context() as m:  # die mid-evaluation: after iteration 0's N and 2 eval episodes
        _crash_once(m, ro, "_save_episode", after_calls=N + 2)
        with pytest.raises(Crash):
            run(cfg, src)
    resumed = make_cfg(base, out, resume=True, eval_rollouts=3)
    resumed.iterations = 1
    history = run(resumed, src)
    assert src.calls == 1 and len(history) == 2
    final = json.loads((out / "iter_001" / "metrics.json").read_text())
    assert final["evaluation"] is True and final["iteration"] == 1 and final["rollouts"] == 3
    assert final["train"] is None and final["buffers"] == {"accumulated": 3, "preferred": 2}
    assert sorted(p.name for p in (out / "iter_001" / "rollouts").glob("ep_*.npz")) == [
        f"ep_{i:04d}.npz" for i in range(3)]
    assert not (out / "iter_001" / "ranking.json").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert [h["iteration"] for h in summary["history"]] == [0, 1]
    longer = make_cfg(base, out, resume=True)  # more iterations after an evaluation: refused, kept
    with pytest.raises(ValueError, match="final-policy evaluation.*iterations=2"):
        run(longer, src)
    assert json.loads((out / "iter_001" / "metrics.json").read_text())["evaluation"] is True
    with pytest.raises(ValueError, match="eval_rollouts.*-1"):
        make_cfg(base, tmp_path / "bad", eval_rollouts=-1)


def test_base_on_the_final_evaluation_scenes_and_resume(base, tmp_path, monkeypatch, capsys):
    """--eval_base: pi_0 rolled out on the final evaluation's env seeds into iter_K/base_rollouts/
    (resumable, episode by episode); the summary keeps it beside an unchanged history."""
    import numpy as np

    import lerobot_prefpi.steering.rollout as ro

    src = CountingSource(str(rankings_dir(tmp_path) / "iter_{iteration:03d}.json"))
    out = tmp_path / "run"

    def cfg_(resume):
        c = make_cfg(base, out, resume=resume, eval_rollouts=3, eval_base=True)
        c.iterations = 1
        return c

    with monkeypatch.context() as m:  # die on the base's third episode: after N + 3 evaluation + 2 base episodes
        _crash_once(m, ro, "_save_episode", after_calls=N + 3 + 2)
        with pytest.raises(Crash):
            run(cfg_(False), src)
    d = out / "iter_001"
    assert not (d / "base_metrics.json").exists()
    kept = {p.name: p.stat().st_mtime_ns for p in (d / "base_rollouts").glob("ep_*.npz")}
    assert sorted(kept) == ["ep_0000.npz", "ep_0001.npz"]
    history = run(cfg_(True), src)
    assert src.calls == 1 and [h["iteration"] for h in history] == [0, 1]
    assert {p.name: p.stat().st_mtime_ns for p in (d / "base_rollouts").glob("ep_*.npz") if p.name in kept} == kept

    def episodes(sub):
        return [(json.loads(p.read_text()), np.load(p.with_suffix(".npz"))["action"])
                for p in sorted((d / sub).glob("ep_*.json"))]

    final, base_eps = episodes("rollouts"), episodes("base_rollouts")
    assert len(base_eps) == 3
    assert [e["seed"] for e, _ in base_eps] == [e["seed"] for e, _ in final]  # the same scenes ...
    # ... and the same noise draws, so identical actions would mean the same policy: pi_0 is not pi_1
    assert any(a.shape != b.shape or not np.array_equal(a, b) for (_, a), (_, b) in zip(base_eps, final))
    summary = json.loads((out / "summary.json").read_text())
    same = summary["base_on_final_scenes"]
    assert same["iteration"] == 0 and same["scenes_of_iteration"] == 1 and same["rollouts"] == 3
    assert same == json.loads((d / "base_metrics.json").read_text())
    assert [h["iteration"] for h in summary["history"]] == [0, 1]
    printed = capsys.readouterr().out
    assert "  0+ " in printed and "final vs base on the same scenes" in printed
    run(cfg_(True), src)  # finished: nothing rolled out again
    assert len(list((d / "base_rollouts").glob("ep_*.npz"))) == 3
    with pytest.raises(ValueError, match="eval_base=true.*eval_rollouts` > 0, got 0"):
        make_cfg(base, tmp_path / "bad", eval_base=True)


def test_bad_ranking_is_rejected_and_nothing_lost(base, tmp_path):
    d = tmp_path / "rankings"
    d.mkdir()
    (d / "iter_000.json").write_text(json.dumps({"order": [0, 1, 1, 2]}))
    out = tmp_path / "run"
    src = CountingSource(str(d / "iter_{iteration:03d}.json"))
    with pytest.raises(ValueError, match=r"duplicates \[1\].*missing ids \[3\]"):
        run(make_cfg(base, out), src)
    assert len(list((out / "iter_000" / "rollouts").glob("ep_*.json"))) == N  # rollouts kept
    (d / "iter_000.json").write_text(json.dumps({"order": [0, 1, 2, 3], "success_overrides": {"0": True}}))
    (d / "iter_001.json").write_text(json.dumps({"order": [3, 2, 1, 0]}))
    run(make_cfg(base, out, resume=True), src)
    m = json.loads((out / "iter_001" / "metrics.json").read_text())
    assert m["buffers"] == {"accumulated": 1, "preferred": 1}  # zero successes in iter 1: buffers kept


def test_bad_configs(base, tmp_path):
    with pytest.raises(ValueError, match=r"top_fraction.*\(0, 1\].*1.5"):
        make_cfg(base, tmp_path / "a", top_fraction=1.5)
    for bad in (0, -2, True):
        with pytest.raises(ValueError, match=r"`uncond_window` must be an integer >= 1.*got"):
            make_cfg(base, tmp_path / "a", uncond_window=bad)
    with pytest.raises(ValueError, match="exactly one rollout target"):
        SteerConfig(policy=make_cfg(base, tmp_path / "b").policy, output_dir=tmp_path / "b")
    # A policy whose features do not match the target: state-only policy, pixels-only env.
    from lerobot.envs.configs import EnvConfig

    cfg = make_cfg(base, tmp_path / "c")
    cfg.env = EnvConfig.get_choice_class("prefpi_widowx")(obs_type="pixels", episode_length=5)
    with pytest.raises(ValueError, match="observation.state"):
        run(cfg, FileSource("unused"))


def test_learned_guidance_weights_through_the_driver_and_resume(base, tmp_path, monkeypatch):
    """--weights.learned: every iteration fits and saves its weights before the fine-tune, the next policy's
    checkpoint carries them (LeRobot loads them back), the reference penalty reads them, and a crash while fitting
    resumes without asking for a ranking again."""
    from lerobot_prefpi.steering import weights as weights_mod
    from lerobot_prefpi.steering.checkpoints import load_policy

    src = CountingSource(str(rankings_dir(tmp_path) / "iter_{iteration:03d}.json"))
    out = tmp_path / "run"

    def cfg(resume=False):
        c = make_cfg(base, out, resume=resume)
        c.weights.learned, c.weights.regions, c.weights.min_episodes = True, 3, 2
        c.train.reference_weight, c.train.reference_learned = 1.0, True
        return c

    with monkeypatch.context() as m:
        _crash_once(m, weights_mod, "fit_iteration_weights", after_calls=1)  # iteration 1's fit dies
        with pytest.raises(Crash):
            run(cfg(), src)
    assert (out / "iter_000" / "weights.json").is_file() and not (out / "iter_001" / "weights.json").exists()
    run(cfg(resume=True), src)
    check_artefacts(out)
    assert src.calls == K
    for k in range(K):
        saved = json.loads((out / f"iter_{k:03d}" / "weights.json").read_text())
        assert saved["config"]["regions"] == 3 and len(saved["report"]["t"]) == 3
        ckpt = json.loads((out / f"iter_{k:03d}" / "pretrained_model" / "config.json").read_text())
        assert ckpt["guidance_weights"] == saved["config"]
    # the later fit kept the first fit's regions
    first = weights_mod.load_weights(out / "iter_000", json.loads((out / "iter_000" / "weights.json").read_text()))
    later = weights_mod.load_weights(out / "iter_001", json.loads((out / "iter_001" / "weights.json").read_text()))
    torch.testing.assert_close(first.centres, later.centres, rtol=0, atol=0)
    policy, _, _ = load_policy(out / "iter_001" / "pretrained_model")
    torch.testing.assert_close(policy.backbone.diffusion.guidance_weights.centres, later.centres, rtol=0, atol=0)
    for bad, match in ((dict(method="ifbc"), "`weights.learned` weighs PrefPI's guidance"),):
        c = make_cfg(base, tmp_path / "bad", **bad)
        c.weights.learned = True
        with pytest.raises(ValueError, match=match):
            c.validate()
    c = make_cfg(base, tmp_path / "bad")
    c.train.reference_weight, c.train.reference_learned = 1.0, True
    with pytest.raises(ValueError, match="`train.reference_learned` holds frames by the learned guidance weights"):
        c.validate()


def test_cli_smoke(base, tmp_path):
    """The console script with LeRobot-style flags (a 1-iteration run)."""
    rk = rankings_dir(tmp_path)
    out = tmp_path / "cli"
    proc = run_cli(["lerobot-prefpi-steer", f"--policy.path={base}", "--env.type=prefpi_widowx",
                    "--env.obs_type=state", "--env.episode_length=10", "--preference.type=file",
                    f"--preference.path={rk}/iter_{{iteration:03d}}.json", "--iterations=1", "--rollouts=4",
                    "--n_envs=2", "--train.steps=2", "--train.batch_size=4", f"--output_dir={out}",
                    "--progress=false"])
    assert "success" in proc.stdout and (out / "iter_000" / "metrics.json").is_file()


def test_ifbc_baseline_trains_on_preferred_only(base, tmp_path):
    src = FileSource(str(rankings_dir(tmp_path) / "iter_{iteration:03d}.json"))
    out = tmp_path / "ifbc"
    cfg = make_cfg(base, out, method="ifbc")
    cfg.iterations = 1
    run(cfg, src)
    m = json.loads((out / "iter_000" / "metrics.json").read_text())
    assert m["train"]["cond_fraction"] == 0.0  # no preference branch
    ck = json.loads((out / "iter_000" / "pretrained_model" / "config.json").read_text())
    assert ck["guidance"]["scale"] == 0.0  # deployed unguided
    with pytest.raises(ValueError, match=r"method.*prefpi.*ifbc.*dpo.*bc"):
        make_cfg(base, tmp_path / "x", method="bc")


def test_guidance_sweep(base, tmp_path):
    from lerobot.envs.configs import EnvConfig

    from lerobot_prefpi.steering.sweep import guidance_sweep
    from lerobot_prefpi.steering.targets import make_target

    env = EnvConfig.get_choice_class("prefpi_widowx")(obs_type="state", episode_length=8)
    targets = [make_target(env) for _ in range(2)]
    try:
        res = guidance_sweep(base, targets, [0.0, 5.0], 2, tmp_path / "sweep", metric="max_height_grasped",
                             progress=False)
    finally:
        for t in targets:
            t.close()
    assert [r.scale for r in res] == [0.0, 5.0]
    assert (tmp_path / "sweep" / "sweep.png").stat().st_size > 1000
    assert len(list((tmp_path / "sweep" / "w_5").glob("ep_*.json"))) == 2
    with pytest.raises(ValueError, match="scales"):
        guidance_sweep(base, targets, [-1.0], 1, tmp_path / "bad", metric="x")


def test_dpo_baseline(base, tmp_path):
    import torch

    from lerobot_prefpi.steering.dpo import dpo_loss
    from lerobot_prefpi.steering.settings import DPOSettings

    s = DPOSettings()
    # Lower error on winners than the reference and higher on losers lowers the loss; beyond the
    # cap the loser term stops paying and the penalty grows.
    base_loss = dpo_loss(torch.zeros(4), torch.zeros(4), s)
    assert dpo_loss(torch.full((4,), -0.01), torch.full((4,), 0.01), s) < base_loss
    assert dpo_loss(torch.zeros(4), torch.full((4,), 0.5), s) > dpo_loss(torch.zeros(4), torch.full((4,), 0.02), s)

    src = FileSource(str(rankings_dir(tmp_path) / "iter_{iteration:03d}.json"))
    out = tmp_path / "dpo"
    cfg = make_cfg(base, out, method="dpo")
    run(cfg, src)
    b = json.loads((out / "iter_001" / "buffers.json").read_text())
    assert len(b["negative"]) == 4  # 2 lowest-ranked per iteration (as many as preferred)
    assert [0, 2] in b["negative"]  # iteration 0's worst-ranked rollout
    m = json.loads((out / "iter_001" / "metrics.json").read_text())
    assert m["train"]["steps"] == STEPS
    assert json.loads((out / "iter_001" / "pretrained_model" / "config.json").read_text())["guidance"]["scale"] == 0.0


def test_guidance_condition_path_and_action_margin_reach_every_checkpoint(base, tmp_path):
    from lerobot_prefpi.policy.guidance import APGConfig
    from lerobot_prefpi.steering.checkpoints import load_policy

    src = FileSource(str(rankings_dir(tmp_path) / "iter_{iteration:03d}.json"))
    out = tmp_path / "run"
    cfg = make_cfg(base, out, guidance=APGConfig(scale=3.0, stop=0.5), condition_path="mlp", action_margin=0.25)
    cfg.iterations = 1
    run(cfg, src)
    saved = json.loads((out / "iter_000" / "pretrained_model" / "config.json").read_text())
    assert saved["guidance"]["type"] == "apg" and saved["guidance"]["stop"] == 0.5
    assert saved["condition_path"] == "mlp"
    bounds = saved["action_bounds"]
    assert len(bounds) == 7 and all(lo <= -1.25 and hi >= 1.25 for lo, hi in bounds)
    policy, _, _ = load_policy(out / "iter_000" / "pretrained_model")
    assert isinstance(policy.config.guidance, APGConfig) and policy.backbone.diffusion.condition_mlp is not None
    torch_bounds = policy.backbone.diffusion.action_bounds
    assert torch_bounds.shape == (7, 2) and float(torch_bounds[0, 0]) == bounds[0][0]


def test_reference_weight_and_ema_in_the_driver(base, tmp_path, monkeypatch):
    """--train.reference_weight holds every iteration's fine-tune to pi_0 (the start policy, frozen,
    not pi_k); --train.ema_decay reaches the fine-tune."""
    import torch

    from lerobot_prefpi.steering import methods as methods_mod
    from lerobot_prefpi.steering import train as train_mod
    from lerobot_prefpi.steering.checkpoints import load_policy

    real, seen = train_mod.finetune, []

    def spy(policy, pre, episodes, uncond, cond, settings, **kw):
        ref = kw["reference"]
        seen.append((settings.ema_decay, settings.reference_weight, ref is not None and not any(
            p.requires_grad for p in ref.parameters()), {k: v.clone() for k, v in ref.state_dict().items()}))
        return real(policy, pre, episodes, uncond, cond, settings, **kw)

    monkeypatch.setattr(methods_mod, "finetune", spy)
    src = FileSource(str(rankings_dir(tmp_path) / "iter_{iteration:03d}.json"))
    out = tmp_path / "run"
    cfg = make_cfg(base, out)
    cfg.train.reference_weight, cfg.train.ema_decay = 1.0, 0.9
    run(cfg, src)
    assert [s[:3] for s in seen] == [(0.9, 1.0, True)] * K
    # pi_0 each time (the condition embedding of a plain checkpoint is new at each load and reaches
    # nothing: its FiLM columns are zero)
    start = {k: v for k, v in load_policy(base)[0].state_dict().items() if "condition_embedding" not in k}
    for *_, ref in seen:
        assert all(torch.equal(ref[k], v) for k, v in start.items())
    pi_1 = load_policy(out / "iter_000" / "pretrained_model")[0].state_dict()
    assert not all(torch.equal(pi_1[k], v) for k, v in start.items())


def test_reference_previous_holds_each_fine_tune_to_pi_k(base, tmp_path, monkeypatch):
    """--train.reference=previous: iteration k's penalty is against pi_k (its start), frozen."""
    import torch

    from lerobot_prefpi.steering import methods as methods_mod
    from lerobot_prefpi.steering import train as train_mod
    from lerobot_prefpi.steering.checkpoints import load_policy

    real, seen = train_mod.finetune, []

    def spy(policy, pre, episodes, uncond, cond, settings, **kw):
        ref = kw["reference"]
        assert not any(p.requires_grad for p in ref.parameters())
        seen.append({k: v.clone() for k, v in ref.state_dict().items()})
        return real(policy, pre, episodes, uncond, cond, settings, **kw)

    monkeypatch.setattr(methods_mod, "finetune", spy)
    out = tmp_path / "run"
    cfg = make_cfg(base, out)
    cfg.train.reference_weight, cfg.train.reference = 1.0, "previous"
    run(cfg, FileSource(str(rankings_dir(tmp_path) / "iter_{iteration:03d}.json")))
    assert len(seen) == K >= 2
    starts = [base] + [out / f"iter_{k:03d}" / "pretrained_model" for k in range(K - 1)]
    for k, (ref, path) in enumerate(zip(seen, starts, strict=True)):
        pi_k = {n: v for n, v in load_policy(path)[0].state_dict().items() if k or "condition_embedding" not in n}
        assert all(torch.equal(ref[n], v) for n, v in pi_k.items()), f"iteration {k}'s reference is not pi_{k}"
    assert not all(torch.equal(seen[1][n], v) for n, v in seen[0].items() if "condition_embedding" not in n)


def test_init_start_fine_tunes_pi_0_every_iteration(base, tmp_path, monkeypatch):
    """--train.init=start: every fine-tune starts from pi_0's weights (the default, from pi_k); the data
    still accumulate, and the run's settings (with --train.ema_decay) reach each fine-tune."""
    import torch

    from lerobot_prefpi.steering import methods as methods_mod
    from lerobot_prefpi.steering import settings as settings_mod
    from lerobot_prefpi.steering import train as train_mod
    from lerobot_prefpi.steering.checkpoints import load_policy

    real, seen = train_mod.finetune, []

    def spy(policy, pre, episodes, uncond, cond, settings, **kw):
        seen.append(({k: v.clone() for k, v in policy.state_dict().items()}, len(uncond), settings))
        return real(policy, pre, episodes, uncond, cond, settings, **kw)

    monkeypatch.setattr(methods_mod, "finetune", spy)
    out = tmp_path / "run"
    cfg = make_cfg(base, out)
    cfg.train.init, cfg.train.ema_decay = "start", 0.5
    run(cfg, FileSource(str(rankings_dir(tmp_path) / "iter_{iteration:03d}.json")))
    assert len(seen) == K >= 2
    start = {k: v for k, v in load_policy(base)[0].state_dict().items() if "condition_embedding" not in k}
    for k, (weights, _, settings) in enumerate(seen):
        assert all(torch.equal(weights[n], v) for n, v in start.items()), \
            f"iteration {k}'s fine-tune did not start at pi_0"
        assert settings.init == "start" and settings.ema_decay == 0.5
    assert seen[-1][1] >= seen[0][1]  # D_acc kept growing
    pi_1 = load_policy(out / "iter_000" / "pretrained_model")[0].state_dict()
    assert not all(torch.equal(pi_1[n], v) for n, v in start.items())
    with pytest.raises(ValueError, match=r"train.init.*\('previous', 'start'\).*got 'base'"):
        settings_mod.TrainSettings(init="base")


def test_policy_overrides_on_the_command_line_reach_the_deployed_policy(base, tmp_path):
    """--policy.path=<plain checkpoint> --policy.n_action_steps=2: the change is in every pi_k."""
    src = FileSource(str(rankings_dir(tmp_path) / "iter_{iteration:03d}.json"))
    out = tmp_path / "run"
    cfg = make_cfg(base, out)
    cfg.iterations = 1
    assert cfg.policy.n_action_steps == 4
    cfg.policy.n_action_steps = 2  # what --policy.n_action_steps=2 does to the parsed config
    run(cfg, src)
    saved = json.loads((out / "iter_000" / "pretrained_model" / "config.json").read_text())
    assert saved["backbone"]["n_action_steps"] == 2 and saved["backbone"]["horizon"] == 8


def test_record_video_keeps_frames_of_a_file_ranked_run(base, tmp_path, capsys):
    """--record_video=true: the rollouts of a run ranked without watching (a file, a scorer) keep what people
    watch, so lerobot-prefpi-rank can show them later; without it, the rank CLI says how to get them."""
    from lerobot_prefpi.ranking_ui.video import views_in
    from lerobot_prefpi.scripts import rank

    rankings = rankings_dir(tmp_path)
    for record, name in ((True, "with"), (False, "without")):
        cfg = make_cfg(base, tmp_path / name, record_video=record)
        cfg.iterations = 1
        run(cfg, FileSource(str(rankings / "iter_{iteration:03d}.json")))
        rollouts = tmp_path / name / "iter_000" / "rollouts"
        views = views_in(rollouts, 0)
        assert bool(views) is record, views
    path, key = next(iter(views_in(tmp_path / "with" / "iter_000" / "rollouts", 0).values()))
    with np.load(path) as data:
        frames = data[key]
    assert frames.ndim == 4 and frames.shape[-1] == 3 and frames.dtype == np.uint8  # (T, H, W, 3)
    # the run's own ranking removed, the rank CLI serves the page: the hint only where nothing is watchable
    for name, hinted in (("without", True), ("with", False)):
        d = tmp_path / name / "iter_000"
        (d / "ranking.json").unlink()
        assert rank.main([str(d), "--port=0", "--timeout_s=0.5"]) == 3
        err = capsys.readouterr().err
        assert ("--record_video=true" in err) is hinted, err


def test_reward_model_through_the_driver_and_resume(base, tmp_path, monkeypatch):
    """--reward_model.fit: each iteration fits the Bradley–Terry model after the selection (warm-started from the
    previous iteration's), saves it beside the checkpoint and reports its accuracy in the iteration's metrics; a crash
    while fitting resumes without asking for a ranking again, and the saved model loads back."""
    from lerobot_prefpi.steering import reward_model as rm

    src = CountingSource(str(rankings_dir(tmp_path) / "iter_{iteration:03d}.json"))
    out = tmp_path / "run"

    def cfg(resume=False):
        c = make_cfg(base, out, resume=resume, method="ifbc")  # any method: the model only reads the labels
        c.reward_model.fit, c.reward_model.steps, c.reward_model.held_out = True, 20, 0.5
        return c

    with monkeypatch.context() as m:
        _crash_once(m, rm, "fit_iteration_reward_model", after_calls=1)  # iteration 1's fit dies
        with pytest.raises(Crash):
            run(cfg(), src)
    assert (out / "iter_000" / "reward_model.json").is_file() and not (out / "iter_001" / "reward_model.json").exists()
    run(cfg(resume=True), src)
    assert src.calls == K
    for k in range(K):
        d = out / f"iter_{k:03d}"
        report = json.loads((d / "reward_model.json").read_text())
        assert report["iterations"] == list(range(k + 1)) and report["warm_started"] == (k > 0)
        # 4 rollouts an iteration, 2 held out: 1 pair each side per iteration so far
        assert report["pairs_fit"] == k + 1 and report["pairs_held_out"] == k + 1
        assert 0.0 <= report["held_out_accuracy"] <= 1.0
        assert (report["next_accuracy"] is None) == (k == 0)
        metrics = json.loads((d / "metrics.json").read_text())
        assert metrics["reward_model"]["held_out_accuracy"] == report["held_out_accuracy"]
        model = rm.load_reward_model(d)
        assert model.shape.input_dim == report["shape"]["input_dim"]
    c = make_cfg(base, tmp_path / "bad")
    c.reward_model.held_out = 1.5
    with pytest.raises(ValueError, match=r"`reward_model\.held_out` must be a share in \[0, 1\)"):
        c.reward_model.__post_init__()
    c = make_cfg(base, tmp_path / "bad")
    c.reward_model.fit, c.rollouts = True, 1
    with pytest.raises(ValueError, match=r"`reward_model\.fit` learns from pairs .* `rollouts` must be >= 2, got 1"):
        c.validate()
