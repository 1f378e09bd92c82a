"""The package's module graph: no import cycles, no module importing another's private names, no module reading
the oracle's private state, no library module importing ``benchmarks``, and every module importable on its own in
a fresh interpreter."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = "cdflow_drake"

KNOWN_PRIVATE_IMPORTS: set = set()
"""Private imports allowed across modules (none): any private import fails."""


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES: dict[str, Path] = {_module_name(p): p for p in sorted((ROOT / PKG).rglob("*.py"))}


def _imports(name: str, path: Path):
    """(imported module, imported names) of every import in the module, in functions too."""
    is_pkg = path.name == "__init__.py"
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, ()
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            yield target, tuple(a.name for a in node.names)


def _owner(target: str) -> str | None:
    """The package module that ``target`` (a dotted name) lives in, or None outside the package."""
    while target and target not in MODULES:
        target = target.rpartition(".")[0]
    return target or None


def _graph() -> dict[str, set[str]]:
    g: dict[str, set[str]] = {m: set() for m in MODULES}
    for m, path in MODULES.items():
        for target, names in _imports(m, path):
            deps = [f"{target}.{n}" if f"{target}.{n}" in MODULES else target for n in names] or [target]
            for d in deps:
                o = _owner(d) if d.startswith(PKG) else None
                if o is not None and o != m and not m.startswith(o + "."):  # a submodule's package is no edge
                    g[m].add(o)
    return g


def _find_cycle(g: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(v: str) -> list[str] | None:
        state[v] = 1
        stack.append(v)
        for w in sorted(g[v]):
            if state.get(w) == 1:
                return [*stack[stack.index(w) :], w]
            if w not in state and (c := visit(w)):
                return c
        state[v] = 2
        stack.pop()
        return None

    for v in sorted(g):
        if v not in state and (c := visit(v)):
            return c
    return None


def test_the_module_graph_finds_a_cycle_when_there_is_one():
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert _find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycles_among_package_modules():
    """Every import counts (top-level and inside functions): a lazy import back is still a cycle."""
    g = _graph()
    assert len(g) > 40 and g["cdflow_drake.planners.reactive"]  # the graph was read
    assert "cdflow_drake.fields.base" not in g["cdflow_drake.oracle"]  # the oracle sits below the fields
    cycle = _find_cycle(g)
    assert cycle is None, " -> ".join(cycle)


def test_no_module_imports_another_modules_private_names():
    bad = set()
    for m, path in MODULES.items():
        for target, names in _imports(m, path):
            if target.startswith(PKG):
                bad |= {(m, target, n) for n in names if n.startswith("_") and not n.startswith("__")}
    assert bad == KNOWN_PRIVATE_IMPORTS


LIBRARY = ("cdflow_drake", "motionbenchmaker_data")
"""The installed library packages: the benchmark CLIs (``benchmarks``) build on them, never the other way."""


def test_no_library_module_imports_benchmarks():
    """Every import of every module of the library (in functions too) names no ``benchmarks`` module."""
    bad, n = [], 0
    for lib in LIBRARY:
        for path in sorted((ROOT / lib).rglob("*.py")):
            n += 1
            name = _module_name(path)
            for target, names in _imports(name, path):
                if target.partition(".")[0] == "benchmarks":
                    bad.append(f"{name}: {target} ({', '.join(names) or 'import'})")
    assert n > 50  # the modules were read
    assert not bad, bad


def test_no_module_reads_the_oracles_private_state():
    """``DrakeOracle``'s contexts and caches are its own; other modules use its public methods."""
    oracle = ROOT / PKG / "oracle.py"
    private = {
        t.attr
        for n in ast.walk(ast.parse(oracle.read_text()))
        if isinstance(n, ast.Assign)
        for t in n.targets
        if isinstance(t, ast.Attribute) and t.attr.startswith("_")
    }
    assert {"_plant_context", "_sg_context"} <= private
    reads = []
    for path in [*(ROOT / PKG).rglob("*.py"), *(ROOT / "benchmarks").glob("*.py")]:
        if path == oracle:
            continue
        for n in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(n, ast.Attribute) and n.attr in private:
                if not (isinstance(n.value, ast.Name) and n.value.id == "self"):
                    reads.append(f"{path.relative_to(ROOT)}:{n.lineno} {ast.unparse(n)}")
    assert not reads, reads


_FRESH_IMPORTS = r"""
import importlib, os, sys
for lib in ("numpy", "scipy", "torch", "casadi", "pydrake.all", "trimesh", "yaml"):  # third-party only, shared
    try:
        importlib.import_module(lib)
    except ImportError:
        pass
assert not [m for m in sys.modules if m.split(".")[0] in ("cdflow_drake", "benchmarks")]
failed = []
for name in sys.argv[1:]:
    pid = os.fork()
    if pid == 0:  # a child with no package module imported yet: this module's own imports must suffice
        try:
            importlib.import_module(name)
        except BaseException as exc:
            print(f"{name}: {type(exc).__name__}: {exc}", flush=True)
            os._exit(1)
        os._exit(0)
    if os.waitpid(pid, 0)[1] != 0:
        failed.append(name)
print("FAILED", *failed)
"""


def test_every_module_imports_in_a_fresh_interpreter():
    """Each module alone, in a fresh process (forked from one that has only the third-party libraries)."""
    names = [m for m in MODULES if not m.endswith("__main__")]
    out = subprocess.run(
        [sys.executable, "-c", _FRESH_IMPORTS, *names], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().splitlines()[-1] == "FAILED", out.stdout[-3000:]


def test_the_planner_registry_metrics_and_tables_do_not_pull_in_drake():
    """What the benchmark CLI reads at import time stays light (no Drake, CasADi or torch)."""
    code = (
        "import sys, benchmarks.mbm, benchmarks.tables, cdflow_drake.metrics, cdflow_drake.planners.status;"
        "heavy = [m for m in ('pydrake', 'casadi', 'torch') if m in sys.modules]; print(heavy)"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]"
