"""The suite cannot hang CI: every test runs under pytest-timeout's limit, set in pyproject.toml.

A browser or a worker that stops answering fails its own test (with every thread's stack) and the
run goes on, instead of eating CI's whole time budget with no report.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_the_project_config_sets_a_per_test_timeout(request):
    assert request.config.pluginmanager.hasplugin("timeout"), "pytest-timeout is not active (pip install '.[test]')"
    assert float(request.config.getini("timeout")) >= 600  # the slowest test takes ~5 min on a loaded machine
    assert float(request.config.getini("faulthandler_timeout")) < float(request.config.getini("timeout"))


def test_a_hanging_test_fails_and_the_next_one_still_runs(tmp_path):
    """The project's own config (its rootdir's pyproject.toml), its limit lowered to 3 s."""
    (tmp_path / "test_hang.py").write_text(textwrap.dedent("""
        import threading

        def test_hangs():
            threading.Event().wait()  # blocks forever, like a socket read with no timeout

        def test_after():
            pass
    """))
    proc = subprocess.run([sys.executable, "-m", "pytest", "-c", str(ROOT / "pyproject.toml"),
                           "--rootdir", str(tmp_path),
                           "-p", "no:cacheprovider", "-o", "timeout=3", "-o", "faulthandler_timeout=0",
                           str(tmp_path / "test_hang.py")],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 1, out
    assert "Timeout" in out and "1 failed, 1 passed" in out, out


def test_slow_tests_get_the_slow_tiers_limit():
    """conftest gives every test marked slow (and no timeout of its own) SLOW_TEST_TIMEOUT_S."""
    import conftest

    class Item:
        def __init__(self, *marks):
            self.marks = [m.mark for m in marks]

        def get_closest_marker(self, name):
            return next((m for m in self.marks if m.name == name), None)

        def add_marker(self, marker):
            self.marks.append(marker.mark)

    slow, fast, own = Item(pytest.mark.slow), Item(), Item(pytest.mark.slow, pytest.mark.timeout(5))
    conftest.pytest_collection_modifyitems(None, [slow, fast, own])
    assert slow.get_closest_marker("timeout").args == (conftest.SLOW_TEST_TIMEOUT_S,)
    assert conftest.SLOW_TEST_TIMEOUT_S > 1200 and fast.get_closest_marker("timeout") is None
    assert own.get_closest_marker("timeout").args == (5,)
