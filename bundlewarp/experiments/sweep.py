"""Executing a sweep of runs: every :class:`~bundlewarp.experiments.runner.RunConfig` as one task,
run in this process (``local``, ``jobs=1``), in ``jobs`` worker processes (``local``, ``jobs > 1``)
or as Ray tasks (``ray``), with one progress bar for the whole sweep.

A task runs (or reuses) its run folder ``root/<run_id>``: a folder whose ``metrics.json`` holds
every asked method is reused; an interrupted one resumes. Runs sharing data and models (same
``model_id``) train them once: the first run of each model goes first, the others wait for it.
Each task writes its output (Warp's native lines included: file descriptors 1 and 2 are
redirected) to ``<folder>/reproduce.log`` and its cost to ``<folder>/reproduce-time.json``
(:func:`run_cost`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import sys
import time
from typing import Iterator, Sequence

from . import report
from .runner import RunConfig, run

__all__ = ["BACKENDS", "COST_FILE", "run_key", "run_task", "run_cost", "execute"]

BACKENDS = ("local", "ray")
#: Per run folder: ``{"wall_s", "cpu_s", "load_start", "load_end"}`` of the task that made it.
COST_FILE = "reproduce-time.json"

Metrics = dict  # {method: {metric: {"mean", "std", "n"}}} as in a run's metrics.json
Results = dict  # {run_key(cfg): (run folder, Metrics)}: what execute() returns


def run_key(cfg: RunConfig) -> str:
    """A run's identity apart from its method list (runs with equal keys share one folder)."""
    d = dataclasses.asdict(cfg)
    d.pop("methods")
    return json.dumps(d, sort_keys=True)


def finished(folder: str, methods: Sequence[str]) -> Metrics | None:
    """The folder's ``metrics.json`` if it holds every one of ``methods``, else ``None``."""
    path = os.path.join(folder, "metrics.json")
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        metrics = json.load(f)
    return metrics if all(m in metrics for m in methods) else None


@contextlib.contextmanager
def _output_to(path: str) -> Iterator[None]:
    """Python's and native (file descriptors 1, 2) stdout and stderr appended to ``path``."""
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    saved = [os.dup(1), os.dup(2)]
    with open(path, "a") as log:
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
        try:
            with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
                yield
        finally:
            for stream in (sys.stdout, sys.stderr, log):
                stream.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)


def run_task(cfg: RunConfig, root: str, quiet: bool | None = None) -> tuple[str, Metrics]:
    """Run (or reuse) ``cfg`` in ``root``; returns ``(folder, metrics)``. The unit of work of every
    backend. ``quiet`` (a worker process): :func:`bundlewarp.progress.set_quiet` first (``None``:
    leave this process's setting)."""
    from ..progress import set_quiet

    folder = os.path.join(root, cfg.run_id())
    done = finished(folder, cfg.methods)
    if done is not None:
        return folder, done
    os.makedirs(folder, exist_ok=True)
    t0, c0, load0 = time.time(), time.process_time(), os.getloadavg()[0]
    with _output_to(os.path.join(folder, "reproduce.log")):
        if quiet is not None:
            set_quiet(quiet)
        run(cfg, root)
    report.write_json_atomic(os.path.join(folder, COST_FILE), {
        "wall_s": time.time() - t0, "cpu_s": time.process_time() - c0, "load_start": load0,
        "load_end": os.getloadavg()[0]})
    done = finished(folder, cfg.methods)
    if done is None:  # the package's source changed while it ran: its digest names another folder
        raise RuntimeError(f"run {folder}: no metrics.json after the run (was the code edited meanwhile? rerun resumes)")
    return folder, done


def run_cost(folder: str) -> dict | None:
    """The cost a run folder's task recorded (:data:`COST_FILE`): wall and CPU seconds (the task's
    process, all its threads) and the 1-minute load average at its start and end; ``None`` for a
    folder made outside a sweep."""
    path = os.path.join(folder, COST_FILE)
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        return json.load(f)


def _schedule(configs: Sequence[RunConfig]) -> tuple[list[RunConfig], dict[str, list[RunConfig]]]:
    """``(first run of each model, {model_id: the runs that wait for it})``."""
    first, waiting = [], {}
    for cfg in configs:
        mid = cfg.model_id()
        if mid in waiting:
            waiting[mid].append(cfg)
        else:
            waiting[mid] = []
            first.append(cfg)
    return first, waiting


def label(cfg: RunConfig) -> str:
    """A run's short name for the progress line: scene, seed, faults or noise scale."""
    extra = [*cfg.faults] + ([f"noise x{cfg.noise_scale:g}"] if cfg.noise_scale != 1.0 else [])
    return f"{cfg.scene} seed {cfg.seed} {','.join(extra) or 'nominal'}"


class _Tally:
    """The sweep's progress: a bar (:func:`bundlewarp.progress.progress`: drawn on a terminal,
    silent after ``set_quiet``) and, where none is drawn and ``lines``, one line per finished run
    (``say``)."""

    def __init__(self, bar, total: int, lines: bool):
        self.bar, self.total, self.lines, self.count, self.t0 = bar, total, lines, 0, time.time()

    def running(self, cfgs: Sequence[RunConfig]) -> None:
        names = [label(c) for c in cfgs]
        self.now = f"{len(names)} running: " + "; ".join(names[:3]) + ("; …" if len(names) > 3 else "")
        self.bar.set_postfix(now=self.now)

    def done(self, cfg: RunConfig) -> None:
        from ..progress import say

        self.count += 1
        self.bar.update()
        if self.lines and not self.bar.drawn:
            elapsed = time.time() - self.t0
            left = elapsed / self.count * (self.total - self.count)
            say(f"[reproduce] {self.count}/{self.total} runs done in {elapsed / 60:.1f} min, ~{left / 60:.0f} min left "
                f"(finished: {label(cfg)})")


def _pool(first: list[RunConfig], waiting: dict, submit, wait_one, tally: _Tally) -> Iterator[tuple[RunConfig, object]]:
    """Submit the first run of each model, and each waiting run once its model's first run is
    done; yields ``(config, finished handle)`` as tasks finish (``submit(cfg) -> handle``,
    ``wait_one(handles) -> a finished one``)."""
    pending = {submit(c): c for c in first}
    while pending:
        tally.running(list(pending.values()))
        handle = wait_one(list(pending))
        cfg = pending.pop(handle)
        yield cfg, handle
        for nxt in waiting.pop(cfg.model_id(), []):
            pending[submit(nxt)] = nxt


def execute(configs: Sequence[RunConfig], root: str, backend: str = "local", address: str | None = None,
            num_cpus: int | None = None, progress: bool = True, jobs: int = 1) -> Results:
    """Run every config in ``root``; ``{run_key: (folder, metrics)}``. ``backend``: ``local``
    (``jobs`` runs at a time: 1 in this process, more in as many worker processes) or ``ray``
    (one task per run, ``num_cpus`` CPUs for a cluster it starts; ``address`` joins a running
    cluster). A bar (or, off a terminal, a line per finished run) shows runs done/total, the runs
    in progress and the time left; nothing after ``set_quiet`` or with ``progress=False``."""
    from ..progress import is_quiet, progress as progress_bar

    if backend not in BACKENDS:
        raise ValueError(f"backend: got {backend!r}; accepted: {list(BACKENDS)}")
    if address is not None and backend != "ray":
        raise ValueError(f"address: given {address!r} with backend {backend!r}; accepted only with backend 'ray'")
    if not (isinstance(jobs, int) and jobs >= 1) or (jobs > 1 and backend != "local"):
        raise ValueError(f"jobs: got {jobs!r} with backend {backend!r}; accepted: an int >= 1 (> 1 only with 'local')")
    os.makedirs(root, exist_ok=True)
    root = os.path.abspath(root)
    first, waiting = _schedule(configs)
    results: Results = {}
    quiet = is_quiet()  # the workers' setting: this process's
    with progress_bar(len(configs), "reproduce", unit="run", enabled=progress) as bar:
        tally = _Tally(bar, len(configs), lines=progress and not quiet)
        if backend == "local" and jobs == 1:
            for cfg in [c for f in first for c in (f, *waiting[f.model_id()])]:
                tally.running([cfg])
                results[run_key(cfg)] = run_task(cfg, root)
                tally.done(cfg)
            return results
        if backend == "local":
            import concurrent.futures as cf
            import multiprocessing

            with cf.ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as ex:
                for cfg, fut in _pool(first, waiting, lambda c: ex.submit(run_task, c, root, quiet),
                                      lambda fs: next(iter(cf.wait(fs, return_when=cf.FIRST_COMPLETED)[0])), tally):
                    results[run_key(cfg)] = fut.result()
                    tally.done(cfg)
            return results
        import ray

        started = not ray.is_initialized()
        if started:
            ray.init(address=address, num_cpus=num_cpus if address is None else None, include_dashboard=False,
                     log_to_driver=False)
        try:
            task = ray.remote(num_cpus=1)(run_task)
            for cfg, ref in _pool(first, waiting, lambda c: task.remote(c, root, quiet),
                                  lambda refs: ray.wait(refs, num_returns=1)[0][0], tally):
                results[run_key(cfg)] = ray.get(ref)
                tally.done(cfg)
        finally:
            if started:
                ray.shutdown()
    return results
