"""Layering: the core (geometry, collision, solvers, models, planners) never imports adapters or I/O libraries.

Every ``.py`` file under the core packages is parsed with ``ast``; absolute and relative imports, and
``importlib.import_module`` / ``__import__`` calls with a literal name, are resolved to module names
and checked against the forbidden list.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CORE = ("geometry", "collision", "solvers", "models", "planners")
FORBIDDEN_TOP = {"pymavlink", "mavsdk", "zenoh", "rerun", "sim"}
FORBIDDEN_FLIGHTSTACK = {"link", "bus", "record", "onboard", "commands", "cli"}


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _resolve_relative(module: str | None, level: int, current: str, is_package: bool) -> str:
    base = current.split(".")
    if not is_package:
        base = base[:-1]
    if level > 1:
        base = base[: len(base) - (level - 1)]
    return ".".join(base + ([module] if module else []))


def imported_modules(source: str, current: str = "flightstack.x.y", is_package: bool = False) -> set[str]:
    """All module names imported by ``source`` (including ``from X import name`` as ``X.name``)."""
    tree = ast.parse(source)
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level:
                mod = _resolve_relative(node.module, node.level, current, is_package)
            out.add(mod)
            out.update(f"{mod}.{alias.name}" for alias in node.names if alias.name != "*")
        elif isinstance(node, ast.Call):
            fn = node.func
            name = fn.attr if isinstance(fn, ast.Attribute) else fn.id if isinstance(fn, ast.Name) else ""
            if name in ("import_module", "__import__") and node.args:
                arg = node.args[0]
                if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                    out.add(arg.value)
    return out


def forbidden(mods: set[str]) -> list[str]:
    bad = []
    for m in sorted(mods):
        parts = m.split(".")
        if (
            parts[0] in FORBIDDEN_TOP
            or parts[0] == "flightstack"
            and len(parts) > 1
            and parts[1] in FORBIDDEN_FLIGHTSTACK
        ):
            bad.append(m)
    return bad


def _core_files() -> list[Path]:
    files = []
    for pkg in CORE:
        files.extend(sorted((ROOT / "flightstack" / pkg).rglob("*.py")))
    return files


def test_core_packages_exist():
    for pkg in CORE:
        assert (ROOT / "flightstack" / pkg / "__init__.py").is_file(), pkg
    assert len(_core_files()) >= len(CORE)


@pytest.mark.parametrize("path", _core_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_core_module_imports_no_adapter(path: Path):
    src = path.read_text(encoding="utf-8")
    mods = imported_modules(src, _module_name(path), path.name == "__init__.py")
    bad = forbidden(mods)
    assert not bad, f"{path.relative_to(ROOT)} imports {bad}; the core layers may not import adapters or I/O"


@pytest.mark.parametrize(
    "src",
    [
        "import zenoh",
        "import rerun as rr",
        "from pymavlink import mavutil",
        "import mavsdk.asyncio",
        "from flightstack.link.frames import enu_to_ned",
        "from flightstack import bus",
        "import flightstack.cli",
        "from sim.plant import Plant",
        "from ...record import recorder",
        "from ... import onboard",
        "def f():\n    import zenoh\n",
        "import importlib\nimportlib.import_module('rerun')",
        "__import__('pymavlink.mavutil')",
    ],
)
def test_checker_catches_forbidden_imports(src: str):
    assert forbidden(imported_modules(src, "flightstack.planners.sub.mod")), src


@pytest.mark.parametrize(
    "src",
    [
        "import numpy as np\nimport scipy.optimize\nimport torch\nimport piqp",
        "from flightstack.geometry import Polytope",
        "from ..collision import scale",
        "from . import base",
        "import simpy",  # not 'sim'
        "from flightstack.linkage import x",  # not 'link'
    ],
)
def test_checker_allows_core_imports(src: str):
    assert not forbidden(imported_modules(src, "flightstack.planners.mod")), src


# ---------------------------------------------------------------- adapters below the planners, no import cycle
NO_PLANNERS = ("flightstack/link", "flightstack/bus", "sim/autopilot*.py", "flightstack/types.py",
               "flightstack/rotations.py", "flightstack/params.py", "flightstack/plan_check.py")


def _files_under(rel: str) -> list[Path]:
    if "*" in rel:
        return sorted(ROOT.glob(rel))
    p = ROOT / rel
    return sorted(p.rglob("*.py")) if p.is_dir() else [p]


@pytest.mark.parametrize("rel", NO_PLANNERS)
def test_link_and_mock_autopilot_import_no_planner(rel: str):
    """The MAVLink layer, the bus and the mock autopilots use flightstack.types, never the planners."""
    files = _files_under(rel)
    assert files and all(f.is_file() for f in files), rel
    for path in files:
        mods = imported_modules(path.read_text(encoding="utf-8"), _module_name(path), path.name == "__init__.py")
        bad = sorted(m for m in mods if m == "flightstack.planners" or m.startswith("flightstack.planners."))
        assert not bad, f"{path.relative_to(ROOT)} imports {bad}"


def _module_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports (module level and inside functions alike)."""
    files = sorted((ROOT / "flightstack").rglob("*.py")) + sorted((ROOT / "sim").rglob("*.py"))
    names = {_module_name(f): f for f in files}
    graph: dict[str, set[str]] = {}
    for name, path in names.items():
        mods = imported_modules(path.read_text(encoding="utf-8"), name, path.name == "__init__.py")
        deps = set()
        for m in mods:
            while m and m not in names:  # "pkg.mod.symbol" -> "pkg.mod"
                m = m.rpartition(".")[0]
            if m and m != name:
                deps.add(m)
        graph[name] = deps
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` as a list of modules (first == last), or None. Packages' ``__init__``
    re-exports count like any import."""
    color: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        color[n] = 1
        stack.append(n)
        for d in sorted(graph.get(n, ())):
            if color.get(d) == 1:
                return stack[stack.index(d):] + [d]
            if d not in color and (c := visit(d)) is not None:
                return c
        stack.pop()
        color[n] = 2
        return None

    for n in sorted(graph):
        if n not in color and (c := visit(n)) is not None:
            return c
    return None


def test_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def test_no_import_cycle():
    """No module of flightstack/ or sim/ imports itself through others; a parent package importing a
    child it re-exports is not a cycle unless the child imports the package back."""
    graph = _module_graph()
    for name in list(graph):  # a module depends on its parent package's __init__ only through explicit imports
        graph[name] = {d for d in graph[name] if not name.startswith(d + ".")}
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


MAX_MODULE_LINES = 600


@pytest.mark.parametrize("pkg", ["flightstack", "sim"])
def test_no_module_over_600_lines(pkg: str):
    """Modules stay small enough to read in one sitting (the restructuring's rule)."""
    big = {str(p.relative_to(ROOT)): n for p in sorted((ROOT / pkg).rglob("*.py"))
           if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_MODULE_LINES}
    assert not big, f"modules over {MAX_MODULE_LINES} lines: {big}"


@pytest.mark.parametrize("pkg", ["flightstack", "sim"])
def test_installed_code_loads_no_tools_script(pkg: str):
    """flightstack/ and sim/ are what gets installed; tools/ is not, so nothing there may be loaded by path."""
    bad = []
    for path in sorted((ROOT / pkg).rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            names_tools = isinstance(node, ast.Constant) and node.value in ("tools", "_benchmeta", "plot_bench")
            loads_by_path = isinstance(node, ast.Attribute) and node.attr == "spec_from_file_location"
            if names_tools or loads_by_path:
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert not bad, f"installed code reaching into tools/: {bad}"
