"""The layout's rules, checked on the source: imports go one way and the folders say it.

core (model, simulation, OCP, SQP, MPC, report) <- quad2d_msgs_util <- */ros/ <- */cli/.
Only ``ros/`` and ``cli/`` modules import rclpy; nothing imports a ``cli/`` module but
``cli/`` itself; ``quad2d_msgs_util`` imports no ``ros/`` module; no import cycles.
Imports inside functions count too (a hidden cycle is still a cycle); imports
under ``if TYPE_CHECKING:`` do not (they never run).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("quad2d_sim", "quad2d_mpc", "quad2d_msgs_util")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def all_modules() -> dict[str, Path]:
    return {
        module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))
    }


def imports_of(path: Path, name: str) -> set[str]:
    """Every module ``path`` imports, anywhere in the file, as absolute dotted names."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    typing_only = {
        id(n)
        for block in ast.walk(tree)
        if isinstance(block, ast.If) and ast.unparse(block.test).endswith("TYPE_CHECKING")
        for stmt in block.body
        for n in ast.walk(stmt)
    }
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue  # annotations only: not imported at run time
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                prefix = ".".join(base)
                target = f"{prefix}.{node.module}" if node.module else prefix
            else:
                target = node.module or ""
            found.add(target)
            # `from pkg import module` imports the module too
            found.update(f"{target}.{alias.name}" for alias in node.names)
    return found


MODULES = all_modules()
GRAPH = {
    name: {m for m in imports_of(path, name) if m in MODULES and m != name}
    for name, path in MODULES.items()
}
RAW = {name: imports_of(path, name) for name, path in MODULES.items()}


def room(name: str) -> str:
    parts = name.split(".")
    return parts[1] if len(parts) > 2 and parts[1] in ("ros", "cli") else "core"


def test_the_layout_has_ros_and_cli_rooms():
    assert {room(m) for m in MODULES} == {"core", "ros", "cli"}
    assert "quad2d_sim.ros.simulator_node" in MODULES and "quad2d_mpc.ros.mpc_node" in MODULES


@pytest.mark.parametrize("name", sorted(MODULES))
def test_only_ros_and_cli_modules_import_rclpy(name):
    uses_rclpy = any(m == "rclpy" or m.startswith("rclpy.") for m in RAW[name])
    if room(name) == "core":
        assert not uses_rclpy, f"{name} imports rclpy but is not in a ros/ or cli/ folder"


@pytest.mark.parametrize("name", sorted(MODULES))
def test_imports_go_one_way(name):
    for target in GRAPH[name]:
        if room(name) == "core":
            assert room(target) == "core", f"{name} (core) imports {target}"
        if room(name) == "ros":
            assert room(target) != "cli", f"{name} (ros) imports {target}"
        if name.startswith("quad2d_msgs_util"):
            assert room(target) == "core" and not target.startswith("quad2d_mpc"), (
                f"{name} imports {target}"
            )


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` (module -> imported modules), or None."""
    state: dict[str, int] = {}  # 1 on the path, 2 done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state:
            found = visit(start)
            if found:
                return found
    return None


def package_imports_only(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """Drop the edges from a module to the packages that contain it (``import a.b.c``
    runs ``a/__init__`` and ``a/b/__init__`` first: that is not a cycle of ours)."""
    return {
        m: {t for t in targets if not m.startswith(t + ".")} for m, targets in graph.items()
    }


def test_no_import_cycles():
    cycle = find_cycle(package_imports_only(GRAPH))
    assert cycle is None, " -> ".join(cycle)


def test_the_cycle_finder_finds_one():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None
