"""The package's rooms import one way (docs/architecture.md): a lower room never imports a higher one.

Read statically from every module's source (function-level imports included), so a lazy import
that breaks the rule fails here too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "lerobot_prefpi"

# room -> rooms (and leaf modules) of lerobot_prefpi it must not import
FORBIDDEN: dict[str, set[str]] = {
    # torch-free leaves
    "ranking": {"policy", "envs", "robots", "steering", "ranking_ui", "scripts", "io"},
    "io": {"policy", "envs", "robots", "steering", "ranking_ui", "scripts", "ranking"},
    "widowx_spec": {"policy", "envs", "robots", "steering", "ranking_ui", "scripts", "io", "ranking"},
    # leaves over LeRobot / MuJoCo
    "policy": {"envs", "robots", "steering", "ranking_ui", "scripts", "ranking", "io"},
    "envs": {"policy", "robots", "steering", "ranking_ui", "scripts", "ranking"},
    "robots": {"steering", "ranking_ui", "scripts", "policy", "ranking"},
    # the ranking page: the ranking leaf and io only, never the driver
    "ranking_ui": {"steering", "scripts", "policy", "envs", "robots"},
    "steering": {"scripts"},
}
# the real arm shares a spec with the sim, not the sim
FORBIDDEN_MODULES = {"robots/widowx250.py": {"envs"}, "robots/config_widowx250.py": {"envs"}}


def _room(path: Path) -> str:
    rel = path.relative_to(PACKAGE)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _imported_rooms(path: Path) -> dict[str, int]:
    """lerobot_prefpi rooms this module imports -> first line."""
    tree = ast.parse(path.read_text(), filename=str(path))
    out: dict[str, int] = {}
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        for name in names:
            parts = name.split(".")
            if parts[0] == "lerobot_prefpi" and len(parts) > 1:
                out.setdefault(parts[1], node.lineno)
    return out


MODULES = sorted(p for p in PACKAGE.rglob("*.py"))


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_lower_rooms_do_not_import_higher_ones(path):
    room = _room(path)
    rel = str(path.relative_to(PACKAGE))
    banned = FORBIDDEN.get(room, set()) | FORBIDDEN_MODULES.get(rel, set())
    bad = {r: line for r, line in _imported_rooms(path).items() if r in banned}
    assert not bad, f"{rel} (room {room!r}) imports {sorted(bad)} at lines {sorted(bad.values())}: see docs/architecture.md"


def test_the_rule_catches_a_violation(tmp_path):
    fake = tmp_path / "mod.py"
    fake.write_text("def f():\n    from lerobot_prefpi.steering.loop import SteeringRun\n")
    assert _imported_rooms(fake) == {"steering": 2}
