"""The package layout (docs/architecture.md): the old flat module names still import.

Every name in `edge.MOVED_MODULES` must give the very module object of its new place,
so users' scripts (README, docs) and `mock.patch` through an old name keep working.
"""

from __future__ import annotations

import functools
import importlib
import subprocess
import sys
from pathlib import Path
from unittest import mock

import edge

ROOT = Path(__file__).resolve().parents[1]


def test_every_old_name_is_the_new_module():
    assert len(edge.MOVED_MODULES) >= 20
    for old, new in edge.MOVED_MODULES.items():
        old_mod = importlib.import_module(old)
        new_mod = importlib.import_module(new)
        assert old_mod is new_mod, old
        assert sys.modules[old] is sys.modules[new] is new_mod
        assert new_mod.__name__ == new and new_mod.__spec__.name == new
        parent, _, leaf = old.rpartition(".")
        assert getattr(sys.modules[parent], leaf) is new_mod


def test_no_file_left_at_an_old_path():
    for old in edge.MOVED_MODULES:
        path = ROOT.joinpath(*old.split("."))
        assert not path.with_suffix(".py").exists() and not path.is_dir(), path


def test_old_names_in_a_fresh_interpreter():
    # old name first (nothing imported yet), then the new one; `from edge import x` too
    code = (
        "import edge.params, edge.core.params as p\n"
        "assert edge.params is p\n"
        "from edge import rawlog, sdnotify\n"
        "import edge.formats.rawlog, edge.service.sdnotify\n"
        "assert rawlog is edge.formats.rawlog and sdnotify is edge.service.sdnotify\n"
    )
    subprocess.run([sys.executable, "-W", "error", "-c", code], check=True, cwd=ROOT)


def test_documented_user_names():
    from drivers.can_adc import AdcDecoder
    from edge.core.derivation import DerivationConfig, SectionDeriver, derive_sections
    from edge.formats import rawlog
    import edge.core.derivation as core

    assert derive_sections is core.derive_sections
    assert SectionDeriver is core.SectionDeriver and DerivationConfig is core.DerivationConfig
    assert rawlog.RawWriter is importlib.import_module("edge.formats.rawlog").RawWriter
    assert AdcDecoder.__module__ == "drivers.can_adc"


def test_patching_through_an_old_name_patches_the_module_that_runs():
    import edge.service.daemon as daemon

    sentinel = object()
    with mock.patch("edge.daemon.Daemon", sentinel):
        assert daemon.Daemon is sentinel
    assert daemon.Daemon is not sentinel


def test_one_exception_root_and_no_problems_attached_at_run_time():
    from drivers.errors import DriverError, SourceStateError, UnknownSourceError
    from edge.core.params import ParameterError, SampleRateError
    from edge.core.route import RouteError
    from edge.depot.aggregate import AggregateError
    from edge.depot.calibration import CalibrationError
    from edge.depot.dataset import DatasetError
    from edge.depot.plots import PlotError
    from edge.depot.query import EngineError
    from edge.depot.report import ReportError
    from edge.errors import RoughlogError
    from edge.formats.rawlog import RawFormatError
    from edge.service.config import ConfigError
    from edge.upload import CredentialError, FileRejected, HashMismatch, OutboxLocked, TransportError, UploadError
    from hil.guest import GuestError
    from hil.netns import NetnsError
    from hil.rigs import RigUnavailable
    from sim.scenario import ScenarioError

    classes = [DriverError, SourceStateError, UnknownSourceError, ParameterError, SampleRateError, RouteError,
               AggregateError, CalibrationError, PlotError, RawFormatError, ConfigError, CredentialError, FileRejected, HashMismatch,
               OutboxLocked, TransportError, UploadError, GuestError, NetnsError, RigUnavailable, ScenarioError,
               DatasetError, EngineError, ReportError]
    for cls in classes:
        assert issubclass(cls, RoughlogError), cls
        assert cls.__name__ in edge.errors.__doc__, f"{cls.__name__} is not in edge.errors' table"
    # the problems of a refused [upload] table are a declared field, one line each
    from edge.upload import UploadConfig

    try:
        UploadConfig.from_mapping({"base_url": "https://depot.example", "bogus": 1, "backoff_factor": 0.5})
    except ParameterError as exc:
        assert exc.problems and all(isinstance(p, str) for p in exc.problems)
        assert any("bogus" in p for p in exc.problems)
    else:
        raise AssertionError("an unknown key was accepted")
    assert ParameterError("one").problems == ["one"]


# -- the import rules of docs/architecture.md, read from the source (ast), not by importing

PACKAGES = ("edge", "drivers", "sim", "hil")


def _module_files() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in (ROOT / pkg).rglob("*.py"):
            parts = p.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return out


@functools.lru_cache(maxsize=1)
def _import_graph() -> dict[str, set[str]]:
    """module -> the project's modules it imports (anywhere in it, lazy imports too)."""
    import ast

    mods = _module_files()

    def resolve(name: str) -> str | None:
        name = edge.MOVED_MODULES.get(name, name)
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {}
    for name, path in mods.items():
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
                    for _ in range(node.level - 1):
                        pkg = pkg.rpartition(".")[0]
                    base = f"{pkg}.{base}" if base else pkg
                # `from pkg import module` imports the module, `from module import name` the module
                targets = [f"{base}.{a.name}" if (f"{base}.{a.name}" in mods or f"{base}.{a.name}" in edge.MOVED_MODULES)
                           else base for a in node.names]
            else:
                continue
            deps.update(r for r in map(resolve, targets) if r is not None)
        deps.discard(name)
        graph[name] = deps
    return graph


def test_only_the_cli_imports_edge_commands_and_drivers_import_nothing_above():
    graph = _import_graph()
    assert "edge.commands.run" in graph and "drivers.adc_source" in graph
    bad = sorted((m, d) for m, deps in graph.items() for d in deps
                 if d.startswith("edge.commands") and not (m.startswith("edge.commands") or m == "edge.cli"))
    assert not bad, f"library modules importing the CLI: {bad}"
    bad = sorted((m, d) for m, deps in graph.items() if m.startswith("drivers") for d in deps
                 if not d.startswith("drivers"))
    assert not bad, f"drivers importing edge/sim/hil: {bad}"


def test_no_import_cycle_among_the_projects_modules():
    graph = _import_graph()
    # Tarjan's strongly connected components; any with more than one module is a cycle
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []
    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10 * len(graph)))

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    assert not cycles, f"import cycles: {cycles}"
