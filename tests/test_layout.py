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
    "memory_dataset": {"policy", "envs", "robots", "steering", "ranking_ui", "scripts", "io", "ranking"},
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
    assert not bad, (f"{rel} (room {room!r}) imports {sorted(bad)} at lines {sorted(bad.values())}: "
                     "see docs/architecture.md")


def test_the_rule_catches_a_violation(tmp_path):
    fake = tmp_path / "mod.py"
    fake.write_text("def f():\n    from lerobot_prefpi.steering.loop import SteeringRun\n")
    assert _imported_rooms(fake) == {"steering": 2}


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE).with_suffix("")
    parts = ["lerobot_prefpi", *rel.parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imported_modules(path: Path, known: set[str]) -> set[str]:
    """The package's modules this file imports (function-level imports included; ``if TYPE_CHECKING:``
    blocks left out: they never run)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    skip = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
            for n in ast.walk(node)}
    out = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        for name in names:
            while name and name not in known:
                name = name.rpartition(".")[0]
            if name:
                out.add(name)
    return out


def import_cycles(paths: list[Path]) -> list[list[str]]:
    """The import cycles among ``paths``' modules (each once, as the modules along it)."""
    names = {_module_name(p): p for p in paths}
    graph = {n: sorted(_imported_modules(p, set(names)) - {n}) for n, p in names.items()}
    cycles, state, stack = [], {}, []

    def visit(n):
        state[n] = "open"
        stack.append(n)
        for m in graph[n]:
            if state.get(m) == "open":
                cycle = stack[stack.index(m):]
                if not any(set(cycle) == set(c) for c in cycles):
                    cycles.append(cycle)
            elif m not in state:
                visit(m)
        stack.pop()
        state[n] = "done"

    for n in sorted(graph):
        if n not in state:
            visit(n)
    return cycles


def test_no_file_imports_itself_through_others():
    """Inside a room, files import one way too (settings modules below the code that uses them)."""
    packages = {p for p in MODULES if p.name == "__init__.py"}  # a package imports its own modules by design
    cycles = import_cycles([p for p in MODULES if p not in packages])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join([*c, c[0]]) for c in cycles)


def test_the_cycle_check_catches_a_circle_between_two_files(tmp_path, monkeypatch):
    pkg = tmp_path / "lerobot_prefpi"
    (pkg / "steering").mkdir(parents=True)
    (pkg / "steering" / "a.py").write_text("from lerobot_prefpi.steering.b import f\n")
    (pkg / "steering" / "b.py").write_text("def f():\n    from lerobot_prefpi.steering import a\n")
    (pkg / "steering" / "c.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                                           "    from lerobot_prefpi.steering.a import x\n")
    monkeypatch.setattr(__import__(__name__), "PACKAGE", pkg)
    cycles = import_cycles(sorted(pkg.rglob("*.py")))
    assert [sorted(c) for c in cycles] == [["lerobot_prefpi.steering.a", "lerobot_prefpi.steering.b"]]
