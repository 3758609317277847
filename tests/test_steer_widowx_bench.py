"""benchmarks/steer_widowx.py: the driver command each method and seed runs."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from types import SimpleNamespace

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import steer_widowx  # noqa: E402


def test_prefpi_extra_options_reach_the_prefpi_runs_only(tmp_path, monkeypatch):
    """--extra goes to every run, --prefpi-extra (options the driver refuses for IFBC / DPO) to PrefPI's only."""
    seen = {}

    def fake_run(cmd, **kw):
        out = Path(next(c for c in cmd if c.startswith("--output_dir=")).split("=", 1)[1])
        seen[next(c for c in cmd if c.startswith("--method="))] = cmd
        out.mkdir(parents=True)
        (out / "summary.json").write_text(json.dumps({"history": [{"iteration": 0}]}))

    monkeypatch.setattr(steer_widowx.subprocess, "run", fake_run)
    args = SimpleNamespace(policy="base", scene=0.2, mirror=False, preference="height", iterations=4, rollouts=50,
                           n_envs=10, ft_steps=300, batch_size=64, lr=3e-5, w=8.0, eval_rollouts=0, env={},
                           extra=["--train.ema_decay=0.995"], prefpi_extra=["--sampler.join_hold=4"],
                           lower_is_better=False, seed_set="tuning", recipe="recipe.yaml")
    for method in ("prefpi", "ifbc", "dpo", "dsrl"):
        assert steer_widowx.run_method(args, method, 1, tmp_path / method) == [{"iteration": 0}]
    assert "--sampler.join_hold=4" in seen["--method=prefpi"]
    for method in ("--method=ifbc", "--method=dpo"):
        assert "--sampler.join_hold=4" not in seen[method] and "--train.ema_decay=0.995" in seen[method]
    assert "--seed=8919" in seen["--method=prefpi"] and "--iterations=4" in seen["--method=dpo"]
    # every run reads the recipe; the baselines leave its guidance weights off, PrefPI keeps them
    assert all("--config_path=recipe.yaml" in cmd for cmd in seen.values())
    for method in ("--method=ifbc", "--method=dpo"):
        assert "--weights.learned=false" in seen[method] and "--train.reference_learned=false" in seen[method]
    assert not any(c.startswith("--weights.") for c in seen["--method=prefpi"])
    # DSRL trains no policy weights (no reference penalty) and learns from the reward model
    dsrl_overrides = {"--train.reference_weight=0", "--reward_model.fit=true", "--weights.learned=false"}
    assert dsrl_overrides <= set(seen["--method=dsrl"])
    assert not any(c.startswith("--reward_model.") for m, cmd in seen.items() if m != "--method=dsrl" for c in cmd)


def test_only_the_options_given_override_the_recipe():
    args = SimpleNamespace(policy="base", scene=None, mirror=False, preference="height", iterations=2, rollouts=10,
                           n_envs=None, ft_steps=None, batch_size=None, lr=None, w=12.0, eval_rollouts=0, extra=[],
                           prefpi_extra=[], lower_is_better=False, seed_set="tuning", recipe="recipe.yaml")
    cmd = steer_widowx.run_command(args, "prefpi", 0, Path("out"))
    assert "--guidance.scale=12.0" in cmd
    assert not any(c.startswith(("--train.steps", "--train.lr", "--n_envs", "--env.")) for c in cmd), cmd


def test_lower_is_better_prefers_lower_in_every_run(tmp_path, monkeypatch):
    """--lower-is-better (the inverted control) reaches the driver as --preference.lower=true, for every method;
    without it no run is told to prefer lower."""
    seen = {}

    def fake_run(cmd, **kw):
        out = Path(next(c for c in cmd if c.startswith("--output_dir=")).split("=", 1)[1])
        seen[out.name] = cmd
        out.mkdir(parents=True)
        (out / "summary.json").write_text(json.dumps({"history": [{"iteration": 0}]}))

    monkeypatch.setattr(steer_widowx.subprocess, "run", fake_run)
    common = dict(policy="base", scene=0.2, mirror=False, preference="height", iterations=2, rollouts=10, n_envs=2,
                  ft_steps=10, batch_size=8, lr=3e-5, w=8.0, eval_rollouts=0, env={}, extra=[], prefpi_extra=[],
                  recipe="recipe.yaml")
    for method in ("prefpi", "ifbc"):
        lower = SimpleNamespace(**common, lower_is_better=True, seed_set="tuning")
        steer_widowx.run_method(lower, method, 0, tmp_path / f"lower_{method}")
    higher = SimpleNamespace(**common, lower_is_better=False, seed_set="tuning")
    steer_widowx.run_method(higher, "prefpi", 0, tmp_path / "higher")
    assert "--preference.lower=true" in seen["lower_prefpi"] and "--preference.lower=true" in seen["lower_ifbc"]
    assert not any("preference.lower" in c for c in seen["higher"])


def test_control_says_whether_the_final_policy_went_down(capsys):
    summary = {"prefpi": {"ratio_same_scenes": 0.87, "ratio_same_scenes_successful": 1.04, "success": [0.9, 0.94]},
               "ifbc": {"ratio_last_vs_first": 0.8, "ratio_last_vs_first_successful": 0.9, "success": [0.9, 0.8]}}
    assert steer_widowx.control(summary) == [True, False]
    out = capsys.readouterr().out
    assert "prefpi: all rollouts 0.87x (down: met); successful rollouts 1.04x (not down: missed)" in out
    assert "ifbc: all rollouts 0.80x (down: met)" in out


def test_the_tuning_and_evaluation_seed_sets_share_no_env_seed():
    """Every env seed the headline's runs use (three seeds, up to 10 iterations x 1000 rollouts) lies in one set
    only."""
    tuning = steer_widowx.episode_seeds("tuning", [0, 1, 2], 10, 1000)
    evaluation = steer_widowx.episode_seeds("evaluation", [0, 1, 2], 10, 1000)
    assert len(tuning) == len(evaluation) == 3 * 11 * 1000
    assert not tuning & evaluation
    assert steer_widowx.env_seed("tuning", 1) == 8919 and steer_widowx.env_seed("evaluation", 0) == 2_000_000


def test_the_runs_env_seeds_come_from_the_seed_set(tmp_path, monkeypatch):
    seen = []

    def fake_run(cmd, **kw):
        seen.append(next(c for c in cmd if c.startswith("--seed=")))
        out = Path(next(c for c in cmd if c.startswith("--output_dir=")).split("=", 1)[1])
        out.mkdir(parents=True)
        (out / "summary.json").write_text(json.dumps({"history": []}))

    monkeypatch.setattr(steer_widowx.subprocess, "run", fake_run)
    args = SimpleNamespace(policy="base", scene=0.2, mirror=False, preference="height", iterations=1, rollouts=4,
                           n_envs=2, ft_steps=10, batch_size=8, lr=3e-5, w=2.0, eval_rollouts=0, env={}, extra=[],
                           prefpi_extra=[], lower_is_better=False, seed_set="evaluation", recipe="recipe.yaml")
    steer_widowx.run_method(args, "prefpi", 2, tmp_path / "a")
    args.seed_set = "tuning"
    steer_widowx.run_method(args, "prefpi", 2, tmp_path / "b")
    assert seen == ["--seed=2015838", "--seed=16838"]


def test_the_demos_highest_is_read_from_the_demos_dataset(tmp_path, capsys):
    import pandas as pd

    episodes = tmp_path / "demos" / "meta" / "episodes" / "chunk-000"
    episodes.mkdir(parents=True)
    pd.DataFrame({"episode_index": [0, 1], "prefpi/metric/max_height_grasped": [0.11, 0.137]}).to_parquet(
        episodes / "file-000.parquet")
    assert steer_widowx.demos_highest(tmp_path / "demos", "max_height_grasped") == 0.137
    assert steer_widowx.demos_highest(tmp_path / "demos", "completion_time") is None
    assert "do not record prefpi/metric/completion_time" in capsys.readouterr().out


def test_table_only_writes_the_tables_the_summary_and_the_plot(tmp_path, monkeypatch, capsys):
    """--table-only over a finished run: the tables, headline.json with its protocol, and the plot (which reads the
    methods only, not the protocol beside them)."""
    def row(k, h, **extra):
        metric = {"max_height_grasped": {"mean": h}}
        return {"iteration": k, "success_rate": 1.0, "metrics": metric, "metrics_successful": metric, "rollouts": 4,
                **extra}

    run = tmp_path / "out" / "height_K1_N4_eval" / "prefpi_seed0"
    run.mkdir(parents=True)
    (run / "summary.json").write_text(json.dumps({"history": [row(0, 0.10), row(1, 0.15, evaluation=True)]}))
    run = tmp_path / "out" / "height_K1_N4_eval" / "fdpp_seed0"  # FDPP's online rollouts count apart
    run.mkdir(parents=True)
    (run / "summary.json").write_text(json.dumps({"history": [
        row(0, 0.10, fdpp={"online_rollouts": 50, "online_steps": 7000}), row(1, 0.11, evaluation=True)]}))
    monkeypatch.setattr(sys, "argv", ["steer_widowx.py", "--table-only", "--methods", "prefpi", "fdpp", "--seeds", "0",
                                      "--iterations", "1", "--rollouts", "4", "--out", str(tmp_path / "out"),
                                      "--seed-set", "evaluation", "--demos", str(tmp_path / "none")])
    steer_widowx.main()
    out = capsys.readouterr().out
    assert "1.50" in out  # final / base over the iterations' own scenes
    assert "prefpi: 4 labelled rollouts\n" in out
    assert "fdpp: 4 labelled rollouts + 50 online rollouts (7000 steps)" in out
    summary = json.loads((tmp_path / "out" / "height_K1_N4_eval" / "headline.json").read_text())
    assert summary["protocol"]["seed_set"] == "evaluation" and summary["prefpi"]["metric_mean"] == [0.10, 0.15]
    assert summary["fdpp"]["interactions"] == {"labelled_rollouts": 4, "online_rollouts": 50, "online_steps": 7000}
    assert (tmp_path / "out" / "height_K1_N4_eval" / "headline.png").stat().st_size > 1000


def test_the_goal_check_of_a_base_that_never_carries_says_so(capsys):
    """A base whose carry is 0 (it never grasps) has no ratio: the goal check says so instead of dividing by 0."""
    pre = {"metric_mean": [0.0, 0.01], "metric_mean_successful": [float("nan"), 0.01], "success": [0.0, 0.5],
           "success_std": [0.0, 0.0], "seeds": 1}
    steer_widowx.goals({"prefpi": pre}, SimpleNamespace())
    out = capsys.readouterr().out
    assert "no ratio: the base's mean is 0 (shift +0.0100; goal 2.0: missed)" in out and "final success 50%" in out
