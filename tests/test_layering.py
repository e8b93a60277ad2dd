"""The package's import graph: no cycle, and the layers anatomy -> tissue -> incision -> envs, with the agent beside
the anatomy and the surgeons and tools above the envs.

Read from the sources (every import statement, in functions too), so a lazy import cannot hide a cycle.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "mani_skill_cataract"
ROOT = PACKAGE.name

# What each subpackage (or top-level module) may import from the package, beside itself. The surgeons and the
# demonstrations drive envs through gym.make and their public attributes, so they import no env module. Anything
# not listed here is above every layer (the registering root, examples, tools, replay).
ALLOWED = {
    "paths": set(),
    "rotations": set(),
    "rendering": set(),
    "anatomy": {"paths"},
    "agents": {"paths", "rotations"},
    "tissue": {"anatomy", "paths", "rotations"},
    "reward": set(),
    "incision": {"anatomy", "tissue", "rotations"},
    "envs": {"anatomy", "agents", "tissue", "incision", "reward", "rendering", "rotations", "paths"},
    "surgeons": {"anatomy", "agents", "incision", "rotations", "paths"},
    "demos": {"anatomy", "agents", "incision", "surgeons", "paths"},
    "evaluate": {"incision", "demos", "paths"},
}
BELOW_ENVS = set(ALLOWED) - {"envs", "surgeons", "demos", "evaluate"}


def module_name(path: Path) -> tuple[str, bool]:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    is_package = parts[-1] == "__init__"
    return ".".join(parts[:-1] if is_package else parts), is_package


def import_graph() -> dict[str, set[str]]:
    """Module -> the package's modules it imports (``from a import b`` counts as importing ``a.b`` when that is a
    module, else ``a``)."""
    raw = {}
    for path in PACKAGE.rglob("*.py"):
        name, is_package = module_name(path)
        here = name.split(".") if is_package else name.split(".")[:-1]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets |= {(a.name, None) for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = ".".join(here[: len(here) - node.level + 1] + [node.module or ""]) if node.level else node.module
                targets |= {(base.rstrip("."), a.name) for a in node.names}
        raw[name] = targets
    graph = {}
    for name, targets in raw.items():
        deps = set()
        for base, attr in targets:
            if not base.startswith(ROOT):
                continue
            deps.add(f"{base}.{attr}" if attr and f"{base}.{attr}" in raw else base)
        graph[name] = {d for d in deps if d in raw and d != name}
    return graph


def layer(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "(root)"


def test_the_graph_is_read_from_every_module():
    graph = import_graph()
    assert len(graph) > 30 and f"{ROOT}.envs.cataract_incision" in graph
    # Known edges: one to a module, one to a package, one across layers.
    assert f"{ROOT}.envs.cataract_scene" in graph[f"{ROOT}.envs.cataract_incision"]
    assert f"{ROOT}.incision" in graph[f"{ROOT}.envs.cataract_incision"]
    assert any(layer(d) == "anatomy" for d in graph[f"{ROOT}.tissue.grid"])


def test_the_package_has_no_import_cycle():
    graph = import_graph()
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(d) :] + [d]))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_each_layer_imports_only_the_layers_below_it():
    graph = import_graph()
    wrong = sorted(
        f"{m} -> {d}"
        for m, deps in graph.items()
        if layer(m) in ALLOWED
        for d in deps
        if layer(d) != layer(m)
        and layer(d) not in ALLOWED[layer(m)]
        and not (m.endswith(".__main__") and layer(d) == "(root)")  # a command registers the envs
    )
    assert not wrong, wrong


def test_the_incision_tracker_and_the_tissue_never_reach_the_env_or_the_agent():
    """The env hands them what they need (removed voxels, the tool's reading, the cutter's samples)."""
    graph = import_graph()
    reach: set[str] = set()
    todo = [m for m in graph if layer(m) in {"incision", "tissue"}]
    while todo:
        m = todo.pop()
        for d in graph[m] - reach:
            reach.add(d)
            todo.append(d)
    assert not {layer(d) for d in reach} & {"envs", "agents", "surgeons", "(root)"}
    assert {layer(d) for d in reach} <= BELOW_ENVS
