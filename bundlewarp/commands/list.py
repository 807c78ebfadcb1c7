"""``bundlewarp list``: the scenes and the methods registry."""

from __future__ import annotations

from ..experiments.methods import METHODS
from ..scenes import REGISTRY

NAME = "list"
ORDER = 10
HELP = "list scenes and methods"


def add_arguments(parser) -> None:
    del parser  # no options


def main(args) -> int:
    del args
    print("scenes: " + ", ".join(sorted(REGISTRY)))
    for m in METHODS.values():
        where = "all scenes" if m.scenes is None else ", ".join(m.scenes)
        print(f"method {m.name:14s} [{where}] {m.description}")
    return 0
