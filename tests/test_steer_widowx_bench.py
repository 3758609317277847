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
                           extra=["--train.ema_decay=0.995"], prefpi_extra=["--guidance_gate_below=0.9"])
    for method in ("prefpi", "ifbc", "dpo"):
        assert steer_widowx.run_method(args, method, 1, tmp_path / method) == [{"iteration": 0}]
    assert "--guidance_gate_below=0.9" in seen["--method=prefpi"]
    for method in ("--method=ifbc", "--method=dpo"):
        assert "--guidance_gate_below=0.9" not in seen[method] and "--train.ema_decay=0.995" in seen[method]
    assert "--seed=8919" in seen["--method=prefpi"] and "--iterations=4" in seen["--method=dpo"]
