"""The `ofmpnet` subcommands: a module of this package is one when it has
- `HELP`: its line in `ofmpnet --help`;
- `add_arguments(parser)`: its flags, the shared ones from `options`;
- `run(args) -> int`: the work, returning the exit status (errors of the user's making raise an
  `OfmpnetError`, which `ofmpnet.cli` turns into one line).

`ofmpnet.cli` finds them here (`command_modules`), so a new command is a new module and nothing else.
"""

from __future__ import annotations

import importlib
import pkgutil
from types import ModuleType

PROTOCOL = ("HELP", "add_arguments", "run")


def command_modules() -> dict[str, ModuleType]:
    """Every command module of this package by its command name (the module's name), in alphabetical order."""
    found = {}
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda info: info.name):
        module = importlib.import_module(f"{__name__}.{info.name}")
        if all(hasattr(module, name) for name in PROTOCOL):
            found[info.name] = module
    return found
