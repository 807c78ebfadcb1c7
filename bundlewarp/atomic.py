"""Atomic file writes: results and checkpoints are written to a temporary file beside the target
and moved onto it, so an interrupted run never leaves a half-written file."""

from __future__ import annotations

import io
import os
import tempfile
from collections.abc import Callable

__all__ = ["write_atomic", "write_torch_atomic"]


def write_atomic(path: str | os.PathLike, write: Callable[[io.IOBase], None], binary: bool = False) -> None:
    """Call ``write(file)`` on a temporary file beside ``path``, then move it onto ``path``."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{os.path.basename(path)}.", suffix=".tmp")
    text_options = {} if binary else {"newline": "", "encoding": "utf-8"}
    try:
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; results are meant to be shared
        with os.fdopen(fd, "wb" if binary else "w", **text_options) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def write_torch_atomic(path: str | os.PathLike, obj) -> None:
    """``torch.save(obj)`` atomically (checkpoints, rollout records)."""
    import torch

    write_atomic(path, lambda f: torch.save(obj, f), binary=True)
