"""Atomic file writes: results and checkpoints are written to a temporary file beside the target
and moved onto it, so an interrupted run never leaves a half-written file. Reading back: a file
that cannot be read (truncated, damaged by hand or by a full disk) is named, moved aside and
treated as missing, so the stage that makes it runs again."""

from __future__ import annotations

import io
import os
import sys
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager

__all__ = ["write_atomic", "atomic_path", "write_torch_atomic", "read_or_discard", "check_writable_folder"]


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


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[str]:
    """A temporary path beside ``path`` with the same extension (for writers that take a file name
    and pick the format by extension: imageio, USD), moved onto ``path`` when the block ends
    without an error and removed otherwise."""
    path = os.fspath(path)
    stem, ext = os.path.splitext(path)
    tmp = f"{stem}.tmp{ext}"
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_torch_atomic(path: str | os.PathLike, obj) -> None:
    """``torch.save(obj)`` atomically (checkpoints, rollout records)."""
    import torch

    write_atomic(path, lambda f: torch.save(obj, f), binary=True)


def read_or_discard(path: str | os.PathLike, read: Callable[[str], object]):
    """``read(path)``; ``None`` when there is no file. A file ``read`` fails on (any exception but
    an interrupt) is named on stderr, moved to ``<path>.corrupt`` (replacing an older one) and
    ``None`` returned, so the caller recomputes it."""
    path = os.fspath(path)
    if not os.path.exists(path):
        return None
    try:
        return read(path)
    except Exception as err:  # noqa: BLE001 -- whatever a damaged file raises: EOFError, RuntimeError, OSError, ...
        aside = path + ".corrupt"
        os.replace(path, aside)
        reason = f"{type(err).__name__}: {err}".splitlines()[0][:200]
        print(f"bundlewarp: {path} is unreadable ({reason}); moved to {aside}, recomputing",
              file=sys.stderr, flush=True)
        return None


def check_writable_folder(path: str | os.PathLike, param: str = "out") -> None:
    """Raise ``ValueError`` naming ``param`` unless ``path`` is a folder this process may write in,
    or can be made one (its nearest existing ancestor is a writable folder). Creates nothing."""
    path = os.path.abspath(os.fspath(path))
    probe = path
    while not os.path.exists(probe):
        probe = os.path.dirname(probe)
    if not os.path.isdir(probe):
        raise ValueError(f"{param}: {probe} is a file, not a folder; accepted: a folder (existing or to be made)")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ValueError(f"{param}: {probe} is not writable by this user; accepted: a folder you may write in")
