"""The subcommands of ``bundlewarp``, one module each.

A module here is a subcommand when it defines ``NAME`` (the word typed after ``bundlewarp``),
``HELP`` (one line), ``add_arguments(parser)`` and ``main(args) -> int`` (the exit status). The
command line (`bundlewarp.cli`) finds them by listing this package, so adding a command is adding
a module; nothing else needs to change. :func:`add_output_arguments` gives a command the shared
``--quiet`` and ``--no-tensorboard`` options.
"""

from __future__ import annotations

import importlib
import pkgutil
from types import ModuleType


def subcommands() -> list[ModuleType]:
    """Every subcommand module of this package, in the order of their ``ORDER`` (then name)."""
    found = []
    for info in pkgutil.iter_modules(__path__):
        module = importlib.import_module(f"{__name__}.{info.name}")
        if all(hasattr(module, attr) for attr in ("NAME", "HELP", "add_arguments", "main")):
            found.append(module)
    return sorted(found, key=lambda m: (getattr(m, "ORDER", 100), m.NAME))


def add_output_arguments(parser, tensorboard: bool = True) -> None:
    """``--quiet`` (the command line applies it: :func:`bundlewarp.progress.set_quiet`) and, for
    commands that train, ``--no-tensorboard``."""
    parser.add_argument("--quiet", action="store_true",
                        help="no progress bars, stage lines or Warp start-up lines on stderr (results still go to "
                             "stdout, warnings and errors to stderr)")
    if tensorboard:
        parser.add_argument("--no-tensorboard", action="store_true",
                            help="write no TensorBoard log of the training (results are the same either way)")
