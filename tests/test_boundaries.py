"""The engine boundary: the package, the planner, the task and the configuration import with no
physics engine installed, and each engine is called from its own package only."""

from __future__ import annotations

import ast
import itertools
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "mushroom_harvest"

BLOCK = """
import importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("pybullet", "pybullet_utils", "pybullet_data", "mujoco"):
            raise ImportError(f"{name} is blocked in this test")
        return None
sys.meta_path.insert(0, Block())
"""


def test_the_planner_imports_with_the_engines_blocked() -> None:
    code = BLOCK + """
import mushroom_harvest, mushroom_harvest.planning.mppi, mushroom_harvest.planning.planner
import mushroom_harvest.task, mushroom_harvest.config, mushroom_harvest.hand
import numpy as np
from mushroom_harvest.planning import MPPI, MppiSettings
from mushroom_harvest.task import twist_grip_bounds
from mushroom_harvest.config import Config

class Quadratic:   # a RolloutEnv with no engine behind it
    action_dim = 7
    action_low, action_high = twist_grip_bounds(Config().mppi, 0.0, 2.0)
    def rollout(self, actions):
        return ((actions - 0.05) ** 2).sum(axis=-1)

mppi = MPPI(MppiSettings.from_config(Config().mppi), seed=0)
for _ in range(30):
    a = mppi.update(Quadratic()).action
assert abs(a[0] - 0.05) < 0.03, a
assert not any(m.split(".")[0] in ("pybullet", "mujoco") for m in sys.modules)
try:
    import mushroom_harvest.sim
except ImportError as exc:
    assert "blocked" in str(exc)
else:
    raise AssertionError("the block did not hold")
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def _imported_modules(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def test_each_engine_is_imported_in_its_own_package_only() -> None:
    homes = {"pybullet": "sim", "pybullet_utils": "sim", "pybullet_data": "sim", "mujoco": "mjsim"}
    wrong = []
    for path in PACKAGE.rglob("*.py"):
        sub = path.relative_to(PACKAGE).parts[0]
        for engine in _imported_modules(path) & set(homes):
            if sub != homes[engine]:
                wrong.append(f"{path.relative_to(PACKAGE)} imports {engine}")
    assert not wrong, wrong


def _unit(path: Path) -> str:
    """The subpackage (or top-level module) a source file belongs to."""
    rel = path.relative_to(PACKAGE).parts
    return rel[0] if len(rel) > 1 else rel[0].removesuffix(".py")


def import_graph() -> dict[str, dict[str, str]]:
    """unit -> {unit it imports: where}, from every import in the source (lazy ones included)."""
    graph: dict[str, dict[str, str]] = {}
    units = {_unit(p) for p in PACKAGE.rglob("*.py")}
    for path in PACKAGE.rglob("*.py"):
        unit = _unit(path)
        here = list(path.relative_to(PACKAGE).parts[:-1])
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.ImportFrom):
                continue
            if node.level:
                base = here[:len(here) - node.level + 1]
                parts = base + (node.module.split(".") if node.module else [node.names[0].name])
            elif node.module and node.module.startswith("mushroom_harvest."):
                parts = node.module.split(".")[1:]
            else:
                continue
            target = parts[0] if parts else ""
            if target in units and target != unit:
                graph.setdefault(unit, {}).setdefault(target, f"{path.relative_to(PACKAGE)}:{node.lineno}")
    return graph


def find_cycle(graph: dict[str, dict[str, str]]) -> list[str]:
    """One cycle of ``graph`` as a path that ends where it starts, or [] (depth-first search)."""
    state: dict[str, int] = {}

    def visit(path: list[str]) -> list[str]:
        node = path[-1]
        state[node] = 1
        for nxt in graph.get(node, {}):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt):], nxt]
            if state.get(nxt) is None and (found := visit([*path, nxt])):
                return found
        state[node] = 2
        return []

    for start in sorted(graph):
        if state.get(start) is None and (found := visit([start])):
            return found
    return []


def test_no_import_cycles_between_subpackages() -> None:
    assert find_cycle({"a": {"b": ""}, "b": {"c": ""}, "c": {"a": ""}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b": ""}, "b": {"c": ""}}) == []
    graph = import_graph()
    assert graph["planning"].keys() >= {"task", "sim", "mjsim"}   # the graph sees lazy imports too
    cycle = find_cycle(graph)
    where = [graph[a][b] for a, b in itertools.pairwise(cycle)]
    assert not cycle, f"import cycle {' -> '.join(cycle)} ({', '.join(where)})"
