"""roughlog edge: the vehicle's software and the depot's analysis of what it recorded.

Data flow: drivers -> timeline -> segments -> sections -> storage -> upload.
Where each stage lives, and the import rules between the packages, is in
docs/architecture.md:

- `edge.core`     the functional core (no threads, files or sockets)
- `edge.formats`  the raw MCAP recording and the summary records
- `edge.service`  the vehicle service (daemon, configuration, storage, status)
- `edge.upload`   store and forward to the depot
- `edge.depot`    depot-side analysis (aggregates, plots, comparison with the truth)
- `edge.commands` one module per `roughlog` sub-command (argparse and printing only)

Old module names
----------------
Until the layout change (issue 18) the modules sat flat in ``edge/``. Users' scripts
and the docs import them by those names (``edge.derivation.derive_sections``,
``edge.rawlog``), so every old name in `MOVED_MODULES` still imports: a finder on
``sys.meta_path`` answers an old name with the module of the new name, the SAME
module object, registered in ``sys.modules`` under both names. Patching through
the old name (``mock.patch("edge.daemon.time")``) therefore patches the module the
code runs in. No file is left at the old paths: the table is the one place.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import types

#: old module name -> its place since the layout change (docs/architecture.md has the table)
MOVED_MODULES: dict[str, str] = {
    # the functional core
    "edge.params": "edge.core.params",
    "edge.receptance": "edge.core.receptance",
    "edge.bands": "edge.core.bands",
    "edge.spectra": "edge.core.spectra",
    "edge.timeline": "edge.core.timeline",
    "edge.segmenter": "edge.core.segmenter",
    "edge.inverse": "edge.core.inverse",
    "edge.derivation": "edge.core.derivation",
    "edge.pipeline": "edge.core.pipeline",
    "edge.route": "edge.core.route",
    "edge.route_sections": "edge.core.route_sections",
    # file formats
    "edge.rawlog": "edge.formats.rawlog",
    # the vehicle service
    "edge.daemon": "edge.service.daemon",
    "edge.config": "edge.service.config",
    "edge.storage": "edge.service.storage",
    "edge.status": "edge.service.status",
    "edge.sdnotify": "edge.service.sdnotify",
    "edge.memory": "edge.service.memory",
    # depot-side analysis
    "edge.aggregate": "edge.depot.aggregate",
    "edge.plots": "edge.depot.plots",
}


class _AliasLoader(importlib.abc.Loader):
    """Loads an old name by importing the new one and handing back that module object."""

    def __init__(self, new_name: str) -> None:
        self.new_name = new_name
        self._own_spec: importlib.machinery.ModuleSpec | None = None

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> types.ModuleType:
        # the import system then files this object under the old name in sys.modules
        # and as the attribute of `edge`
        module = importlib.import_module(self.new_name)
        self._own_spec = module.__spec__
        return module

    def exec_module(self, module: types.ModuleType) -> None:
        # nothing to run (the module ran once, under its new name); the import system
        # has just set __spec__ to the alias's: give the module its own back
        module.__spec__ = self._own_spec


class _MovedModuleFinder(importlib.abc.MetaPathFinder):
    """Finds the old names of `MOVED_MODULES`, and nothing else."""

    def find_spec(self, fullname: str, path: object = None,
                  target: types.ModuleType | None = None) -> importlib.machinery.ModuleSpec | None:
        new_name = MOVED_MODULES.get(fullname)
        if new_name is None:
            return None
        return importlib.machinery.ModuleSpec(fullname, _AliasLoader(new_name))


if not any(isinstance(f, _MovedModuleFinder) for f in sys.meta_path):
    sys.meta_path.insert(0, _MovedModuleFinder())
