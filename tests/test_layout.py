"""The layout's rules, checked by walking every import of the project's code (lazy imports
inside functions included): no import cycle; services/ -> common/, never back; the pure
coverage core (everything the module with coverage_step imports from the project) imports no
Zenoh, MCAP, OpenCV, serial or matplotlib. See docs/architecture.md."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "services")
HEAVY = ("zenoh", "mcap", "cv2", "serial", "matplotlib")
CORE = "common.coverage.laws"  # the module with coverage_step


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = path
    return out


MODULES = _modules()


def _imports(name: str) -> tuple[set[str], set[str]]:
    """(project modules, other top-level packages) that module `name` imports anywhere in it.

    `from a.b import c` is an import of a.b.c when that is a module, else of a.b. A package's
    __init__ run by importing one of its submodules is not counted (it only hands names on)."""
    path = MODULES[name]
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    is_pkg = path.name == "__init__.py"
    project, other = set(), set()

    def add(module: str) -> None:
        if module.split(".")[0] in PACKAGES:
            if module in MODULES:
                project.add(module)
        else:
            other.add(module.split(".")[0])

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative import: resolve against this module's package
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[:len(base) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            if module == "__future__":
                continue
            subs = [f"{module}.{a.name}" for a in node.names if f"{module}.{a.name}" in MODULES]
            for sub in subs:
                add(sub)
            if len(subs) < len(node.names):
                add(module)
    project.discard(name)
    return project, other


GRAPH = {name: _imports(name) for name in MODULES}


def test_the_walk_sees_the_project():
    # the walk must find the edges it judges: a broken walk would pass every rule below
    assert CORE in MODULES and "services.cli" in MODULES and len(MODULES) > 60
    assert "common.coverage.anisotropic" in GRAPH[CORE][0]
    assert "zenoh" in GRAPH["common.bus"][1]
    assert "common.coverage.laws" in GRAPH["services.planner.service"][0]
    lazy = GRAPH["services.recorder.commands"][0]  # its handlers import their modules when they run
    assert {"services.recorder.replay", "services.recorder.analyze"} <= lazy


def test_no_import_cycle():
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done
    stack: list[str] = []
    cycles = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(GRAPH[node][0]):
            if state.get(nxt) == 1:
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for name in sorted(GRAPH):
        if name not in state:
            visit(name)
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_services_depend_on_common_never_back():
    back = {name: sorted(m for m in GRAPH[name][0] if m.startswith("services"))
            for name in GRAPH if name.startswith("common")}
    assert not {k: v for k, v in back.items() if v}, back


def _core_modules() -> set[str]:
    seen, todo = set(), [CORE]
    while todo:
        name = todo.pop()
        if name not in seen:
            seen.add(name)
            todo.extend(GRAPH[name][0])
    return seen


def test_the_pure_coverage_core_imports_no_io_library():
    core = _core_modules()
    assert {"common.coverage.disk.cells", "common.coverage.anisotropic", "common.coverage.types"} <= core
    assert not any(m.startswith("services") for m in core), sorted(core)
    heavy = {name: sorted(set(HEAVY) & GRAPH[name][1]) for name in core}
    assert not {k: v for k, v in heavy.items() if v}, heavy


def test_importing_the_core_loads_no_io_library():
    code = (f"import sys, {CORE}, common.coverage.simulate, common.files.scenario, common.files.agents; "
            f"print(','.join(sorted(m for m in {HEAVY!r} if m in sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", out.stdout


def test_angles_load_without_shapely():
    # the driver and the tracker take their one wrap and rotation without the geometry core
    code = "import sys, common.angles; print('shapely' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
