"""The CLIs explain themselves: help lists choices and defaults; bad arguments end in one line."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import lerobot_prefpi  # noqa: F401
from helpers import widowx_base_policy

BIN = Path(sys.executable).parent


@pytest.fixture(autouse=True)
def _restore_logging():
    """The CLIs' main() installs its own root handlers on the captured stderr: put pytest's back."""
    import logging

    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    return widowx_base_policy(tmp_path_factory.mktemp("cli"))


def run_main(monkeypatch, capsys, module: str, argv: list[str]) -> tuple[int, str]:
    """A CLI's main() in this process: (exit code, stderr)."""
    import importlib

    monkeypatch.setattr(sys, "argv", [module, *argv])
    with pytest.raises(SystemExit) as exc:
        importlib.import_module(f"lerobot_prefpi.scripts.{module}").main()
    return exc.value.code, capsys.readouterr().err


@pytest.mark.parametrize("args, message", [
    (["--env.type=prefpi_widowz"], r"--env\.type='prefpi_widowz' is not one of: .*prefpi_widowx"),
    (["--env.type=prefpi_widowx", "--preference.type=hight"], r"--preference\.type='hight' is not one of: .*height"),
    (["--env.type=prefpi_widowx", "--method=ifcb"], r"--method='ifcb' is not one of: dpo, dsrl, fdpp, ifbc, prefpi"),
    (["--env.type=prefpi_widowx", "--guidance.type=apq"],
     r"--guidance\.type='apq' is not one of: apg, cfg, cfg_zero_star"),
    (["--env.type=prefpi_widowx", "--top_fraction=1.5"], r"`top_fraction` must be in \(0, 1\], got 1\.5"),
    (["--env.type=prefpi_widowx", "--sampler.join_hold=-1"],
     r"`sampler\.join_hold` must be a number of chunk entries"),
    (["--env.type=prefpi_widowx", "--train.reference_cond_weight=0.3"],
     r"`train.reference_cond_weight` .* needs `train.reference_weight` > 0"),
])
def test_steer_bad_arguments_end_in_one_line(base, monkeypatch, capsys, tmp_path, args, message):
    code, err = run_main(monkeypatch, capsys, "steer", [f"--policy.path={base}", *args,
                                                        f"--output_dir={tmp_path / 'out'}"])
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("lerobot-prefpi-steer: error: ")
    import re

    assert re.search(message, lines[0]), lines[0]


@pytest.mark.parametrize("flag", ["--train.branch_difference_weight=0.1", "--guidance.smooth_degree=1",
                                  "--guidance.smooth_from=0.5", "--guidance.carry_after_stop=true",
                                  "--train.reference_noise_above=0.5", "--train.anchor_dataset=x",
                                  "--guidance_gate_below=0.9", "--guidance_near_within=0.15",
                                  "--guidance.unguided_dims=[6]", "--guidance.gate_off_scale=0",
                                  "--train.reference_state_above=0.9", "--train.reference_hold_before_s=1.0"])
def test_removed_options_are_unknown_arguments(base, monkeypatch, capsys, tmp_path, flag):
    """Options measured without a gain, or hand-set regions replaced by the learned guidance weights, and
    removed: the driver's parser (draccus) refuses them as unknown."""
    code, err = run_main(monkeypatch, capsys, "steer", [f"--policy.path={base}", "--env.type=prefpi_widowx", flag,
                                                        f"--output_dir={tmp_path / 'out'}"])
    assert code == 2 and "Traceback" not in err, err
    assert err.strip().splitlines()[-1].endswith(f"error: unrecognized arguments: {flag}"), err
    assert not (tmp_path / "out").exists()


def test_missing_checkpoint_says_so(monkeypatch, capsys, tmp_path):
    code, err = run_main(monkeypatch, capsys, "steer", [f"--policy.path={tmp_path / 'nope'}",
                                                        "--env.type=prefpi_widowx"])
    assert code == 2 and "no checkpoint found at" in err and "Traceback" not in err
    (tmp_path / "empty").mkdir()
    code, err = run_main(monkeypatch, capsys, "sweep", [f"--policy.path={tmp_path / 'empty'}",
                                                        "--env.type=prefpi_widowx"])
    assert code == 2 and "has no config.json" in err


def test_help_lists_choices_and_defaults():
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    out = subprocess.run([str(BIN / "lerobot-prefpi-steer"), "--help"], capture_output=True, text=True, env=env,
                         timeout=300).stdout
    for needle in ("prefpi | ifbc", "(default: prefpi)", "--guidance.type {cfg,apg,cfg_zero_star}",
                   "--preference.type {", "branch: P(uncond)", "post_success_steps", "(default: 10)",
                   "optimizer steps per iteration", "Hub dataset repo"):
        assert needle in " ".join(out.split()), needle
    for prog, needle in (("lerobot-prefpi-sweep", "guidance scales w"), ("lerobot-prefpi-demos", "transport height"),
                         ("lerobot-prefpi-rank", "the driver's --top_fraction")):
        text = subprocess.run([str(BIN / prog), "--help"], capture_output=True, text=True, env=env, timeout=300).stdout
        assert needle in " ".join(text.split()), (prog, needle)


def test_console_script_exit_code_and_no_traceback(tmp_path):
    proc = subprocess.run([str(BIN / "lerobot-prefpi-steer"), f"--policy.path={tmp_path / 'missing'}",
                           "--env.type=prefpi_widowx"], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert proc.returncode == 2 and "Traceback" not in proc.stderr + proc.stdout
    assert [ln for ln in proc.stderr.splitlines() if ln.strip()] == [
        f"lerobot-prefpi-steer: error: --policy.path={tmp_path / 'missing'}: no checkpoint found at "
        f"{(tmp_path / 'missing').resolve()} (HF_HUB_OFFLINE is set, so Hub repo ids are not looked up)"]
