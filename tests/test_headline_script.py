"""benchmarks/headline.sh: its PrefPI settings are the main job's, and bad input stops it with a message that names
the variable (the runs themselves are benchmarks/steer_widowx.py's, tested in test_steer_widowx_bench.py)."""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HEADLINE = ROOT / "benchmarks" / "headline.sh"
MAIN_JOB = ROOT / "examples" / "widowx_height.sh"
# the steering options that make the recipe (sizes, seeds and paths aside)
RECIPE = re.compile(r"""--((?:guidance[._][\w.]+)|uncond_window|train\.(?:ema_decay|reference_\w+))=("\$\w+"|[^\s'"]+)""")


def _defaults(script: str) -> dict[str, str]:
    return dict(re.findall(r'^(\w+)="\$\{\1:-([^}]*)\}"', script, flags=re.M))


def _recipe(text: str, defaults: dict[str, str]) -> dict[str, str]:
    out = {}
    for name, value in RECIPE.findall(text):
        value = value.strip('"')
        out[name] = defaults[value[1:]] if value.startswith("$") else value
    return out


def test_headline_runs_the_main_jobs_steering_settings():
    main = MAIN_JOB.read_text()
    start = main.index("$BIN/lerobot-prefpi-steer")
    steer = main[start:main.index("--output_dir", start)]
    main_recipe = _recipe(steer, _defaults(main))
    head = HEADLINE.read_text()
    arrays = re.search(r"^PREFPI=\((.*?)\)\nALL=\((.*?)\)$", head, flags=re.M | re.S)
    assert arrays, "benchmarks/headline.sh lost its PREFPI / ALL arrays"
    head_recipe = _recipe(arrays.group(1) + " " + arrays.group(2), {})
    head_recipe["guidance.scale"] = _defaults(head)["GUIDANCE"]
    assert len(main_recipe) >= 12, main_recipe
    assert head_recipe == main_recipe


def _run(tmp_path, **env):
    return subprocess.run(["bash", str(HEADLINE)], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "OUT": str(tmp_path / "out"), **env})


def test_headline_without_a_base_policy_names_POLICY(tmp_path):
    proc = _run(tmp_path, POLICY=str(tmp_path / "nowhere"))
    assert proc.returncode == 2
    assert "POLICY=" in proc.stderr and "nowhere" in proc.stderr and "widowx_height.sh" in proc.stderr
    assert not (tmp_path / "out").exists()


def test_headline_refuses_an_unknown_part_before_running_anything(tmp_path):
    policy = tmp_path / "base"
    policy.mkdir()
    (policy / "model.safetensors").write_bytes(b"")
    proc = _run(tmp_path, POLICY=str(policy), PARTS="up sideways")
    assert proc.returncode == 2
    assert "PARTS has 'sideways'" in proc.stderr and "up, lower or time" in proc.stderr
    assert not (tmp_path / "out" / "logs").exists()
