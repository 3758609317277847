"""scripts/setup.sh with the dependency cache: two clones share one cached dependency venv, and
each clone's .venv runs that clone's code and commands, whichever clone was set up last."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def deps_venv() -> Path | None:
    """The cached dependency venv this checkout's .venv is layered on (None: a plain .venv)."""
    import sysconfig

    layer = Path(sysconfig.get_paths()["purelib"]) / "_prefpi_deps.pth"
    if not layer.is_file():
        return None
    site = layer.read_text().split("addsitedir('", 1)[1].split("')", 1)[0]
    return Path(site).parents[2]  # <venv>/lib/python3.12/site-packages


def clone(dst: Path) -> Path:
    """A copy of this checkout's tracked and new files (not its .venv or outputs)."""
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True,
                           text=True, check=True).stdout.split()
    for f in files:
        if (ROOT / f).is_file():
            (dst / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / f, dst / f)
    return dst


@pytest.mark.slow
def test_two_clones_share_the_cache_and_keep_their_own_venv(tmp_path):
    deps = deps_venv()
    if deps is None:
        pytest.skip("this checkout's .venv is not layered on a dependency cache (PREFPI_VENV_CACHE=off)")
    env = {**os.environ, "PREFPI_VENV_CACHE": str(deps.parent)}
    a, b = clone(tmp_path / "a"), clone(tmp_path / "b")
    for c in (a, b):  # b last: under the old layout, a's commands then ran b's code
        proc = subprocess.run(["bash", "scripts/setup.sh"], cwd=c, env=env, capture_output=True, text=True,
                              timeout=600)
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
        assert "creating" not in proc.stdout  # the cache was reused, not rebuilt
    for c in (a, b):
        venv = c / ".venv"
        assert venv.is_dir() and not venv.is_symlink()
        code = "import lerobot_prefpi, lerobot, torch; print(lerobot_prefpi.__file__)"
        out = subprocess.run([str(venv / "bin" / "python"), "-c", code], capture_output=True, text=True,
                             cwd=tmp_path, check=True).stdout.strip()
        assert Path(out).is_relative_to(c / "src"), out
        for cmd in ("lerobot-prefpi-steer", "lerobot-train", "pytest"):  # ours and the dependencies'
            assert (venv / "bin" / cmd).read_text().splitlines()[0] == f"#!{venv}/bin/python", cmd
        # LeRobot's plugin discovery finds this clone's policy through its own entry point
        help_out = subprocess.run([str(venv / "bin" / "lerobot-train"), "--help"], capture_output=True, text=True,
                                  cwd=tmp_path, timeout=300)
        assert "prefpi" in help_out.stdout, help_out.stderr[-2000:]
    # the cache holds the dependencies only: no clone's project or commands
    assert not list((deps / "bin").glob("lerobot-prefpi-*"))
    assert subprocess.run([str(deps / "bin" / "python"), "-c", "import lerobot_prefpi"], cwd=tmp_path,
                          capture_output=True).returncode != 0
