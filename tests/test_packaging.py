"""Packaging: console scripts, optional extras, and the paths that run when an extra is not installed."""

from __future__ import annotations

import fnmatch
import importlib
import importlib.metadata as md
import inspect
import json
import os
import re
import subprocess
import sys
import sysconfig
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
REINSTALL = "re-run python3 -m pip install -e '.[dev]'"


def _pyproject() -> dict:
    tomllib = pytest.importorskip("tomllib", reason="reading pyproject.toml needs Python >= 3.11 (tomllib)")
    return tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))


def _blocker(*names: str) -> str:
    """Source that makes the top-level modules ``names`` unimportable (as if not installed)."""
    return (
        "import sys\n"
        "class _Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        f"        if name.split('.')[0] in {names!r}:\n"
        "            raise ImportError(f'No module named {name!r} (blocked by the test)')\n"
        "sys.meta_path.insert(0, _Block())\n"
    )


# ----------------------------------------------------------------------------------------------- console scripts
def test_installed_scripts_are_the_ones_in_pyproject():
    scripts = _pyproject()["project"]["scripts"]
    installed = {
        ep.name: ep.value for ep in md.distribution("cdflow-drake").entry_points if ep.group == "console_scripts"
    }
    assert installed == scripts, f"the installed console scripts are stale: {REINSTALL}"


@pytest.mark.parametrize("name", sorted(_pyproject()["project"]["scripts"]) if sys.version_info >= (3, 11) else [])
def test_script_resolves_to_a_main_taking_argv(name):
    module, _, attr = _pyproject()["project"]["scripts"][name].partition(":")
    fn = getattr(importlib.import_module(module), attr)
    assert callable(fn), f"{name}: {module}:{attr} is not callable"
    argv = inspect.signature(fn).parameters.get("argv")
    assert argv is not None and argv.default is None, f"{name}: {module}:{attr} must take argv=None"


def _script(name: str) -> str:
    path = Path(sysconfig.get_path("scripts")) / name
    if not path.exists():
        pytest.fail(f"console script {name} is not installed at {path}: {REINSTALL}")
    return str(path)


@pytest.mark.parametrize(("name", "needle"), [("cdflow-mbm", "--planner"), ("mbm-data", "install")])
def test_script_help_runs(name, needle):
    p = subprocess.run([_script(name), "--help"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.startswith("usage:") and needle in p.stdout


# ----------------------------------------------------------------------------------------------- extras
def test_optional_packages_are_extras_not_dependencies():
    project = _pyproject()["project"]
    deps = " ".join(project["dependencies"])
    extras = {k: " ".join(v) for k, v in project["optional-dependencies"].items()}
    assert "numba" not in deps and "ray" not in deps
    assert "numba" in extras["fast"] and "numba" in extras["dev"]  # CI keeps the compiled paths and their tests
    assert "ray" in extras["ray"] and "ray" not in extras["dev"]
    assert "ompl" in extras["peers"] and "notebooks" in extras
    # qpsolvers is the design's QP layer (a dependency); its solvers are the qp extra, and in dev so CI tests them
    assert "qpsolvers" in deps and "qpsolvers" not in extras["qp"]
    from cdflow_drake.planners.backends import get_solver, solver_names

    packages = {get_solver(n).requires for n in solver_names(group="qpsolvers")}
    assert packages == {d.split(">")[0] for d in project["optional-dependencies"]["qp"]}
    assert packages <= {d.split(">")[0] for d in project["optional-dependencies"]["dev"]}


def _field_values() -> dict:
    """sdf, cdf and cdflow values and gradients on MBM box_panda 1 (self-contained: also run in a subprocess)."""
    import sys

    import numpy as np

    import motionbenchmaker_data as mbm
    from cdflow_drake.compiled import HAVE_NUMBA
    from cdflow_drake.fields import Scene, make_field

    problem = mbm.load_problem("box_panda", 1)
    scene = Scene.from_problem(problem)
    rng = np.random.default_rng(0)
    qs = [problem.start, problem.goal, problem.start + 0.3 * rng.standard_normal((3, 7))]
    out = {"numba": HAVE_NUMBA, "numba_imported": "numba" in sys.modules}
    for name in ("sdf", "cdf", "cdflow"):
        field = make_field(name, scene)
        out[name] = [[r.value.tolist(), r.grad.tolist()] for r in map(field.evaluate, qs)]
    return out


def test_fields_without_numba_match_the_compiled_paths():
    """With numba unimportable the numpy paths run with no error and give the compiled paths' values."""
    from cdflow_drake.compiled import HAVE_NUMBA

    if not HAVE_NUMBA:
        pytest.skip("needs numba for the compiled reference (pip install -e '.[fast]')")
    code = _blocker("numba", "llvmlite") + inspect.getsource(_field_values) + "print(json.dumps(_field_values()))"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("CDFLOW_DRAKE_NO_NUMBA", None)
    proc = subprocess.Popen(
        [sys.executable, "-c", "import json\n" + code],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    ref = _field_values()  # meanwhile, in this process with numba
    out, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err[-3000:]
    got = json.loads(out.splitlines()[-1])
    assert ref["numba"] and not got["numba"] and not got["numba_imported"]
    for name in ("sdf", "cdf", "cdflow"):
        for (v_ref, g_ref), (v, g) in zip(ref[name], got[name], strict=True):
            np.testing.assert_allclose(v, v_ref, atol=1e-6, err_msg=name)
            np.testing.assert_allclose(g, g_ref, atol=1e-6, err_msg=name)


def test_ray_executor_without_ray_says_how_to_install(tmp_path, monkeypatch, capsys):
    from benchmarks import mbm
    from benchmarks.common import UsageError
    from benchmarks.runner import make_executor

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError, as when not installed
    with pytest.raises(UsageError, match=r"the ray executor needs ray: pip install -e '\.\[ray\]'"):
        make_executor("ray", 1)
    args = ["--field", "sdf", "--solver", "osqp", "--sets", "box_panda", "--problems", "1", "--executor", "ray"]
    rc = mbm.main([*args, "--out", str(tmp_path), "--no-progress", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "the ray executor needs ray: pip install -e '.[ray]'" in err and "Traceback" not in err
    assert not (tmp_path / "results.jsonl").exists()


# ----------------------------------------------------------------------------------------------- layout and docs
_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
"""A markdown link or image: ``[text](target)``, ``![alt](target "title")``."""


def _relative_links(path: Path) -> list[str]:
    """The relative link targets (no URL, no anchor-only link) of a markdown file, fenced code blocks aside."""
    text = re.sub(r"^```.*?^```", "", path.read_text(encoding="utf-8"), flags=re.S | re.M)
    targets = (m.group(1) for m in _LINK.finditer(text))
    return [t for t in targets if not re.match(r"[a-z][a-z0-9+.-]*:|#", t)]


def _markdown_pages() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "research").rglob("*.md"))]


def test_the_link_check_reads_links_and_finds_a_broken_one(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("[a](a.md#x) ![b](img/b.png) [c](https://x.org) [d](#top)\n```\n[e](in-code.md)\n```\n")
    assert _relative_links(page) == ["a.md#x", "img/b.png"]
    (tmp_path / "a.md").write_text("")
    broken = [t for t in _relative_links(page) if not (tmp_path / t.partition("#")[0]).exists()]
    assert broken == ["img/b.png"]


def test_every_relative_link_in_the_readme_docs_and_research_notes_resolves():
    pages = _markdown_pages()
    assert ROOT / "docs" / "index.md" in pages and ROOT / "research" / "README.md" in pages
    broken = [
        f"{page.relative_to(ROOT)}: {target}"
        for page in pages
        for target in _relative_links(page)
        if not (page.parent / target.partition("#")[0]).exists()
    ]
    assert sum(len(_relative_links(p)) for p in pages) > 50  # the links were read
    assert not broken, broken


def test_research_is_not_installed_and_has_no_console_script():
    """``research/`` (measuring tools, notes) is outside the package: not found by setuptools, no script runs it."""
    project = _pyproject()
    include = project["tool"]["setuptools"]["packages"]["find"]["include"]
    assert not any(fnmatch.fnmatch(name, pattern) for name in ("research", "research.tools") for pattern in include)
    assert not [v for v in project["project"]["scripts"].values() if v.startswith("research")]
    assert (ROOT / "research" / "tools" / "__init__.py").is_file()


def test_benchmarks_hold_only_the_commands():
    """``benchmarks/`` is the commands a user runs and their shared parts (<= 3,000 lines); the library is elsewhere."""
    root = Path(__file__).resolve().parents[1] / "benchmarks"
    n = sum(len(p.read_text().splitlines()) for p in root.glob("*.py"))
    assert n <= 3000, f"benchmarks/ has {n} lines: move library code into cdflow_drake"
