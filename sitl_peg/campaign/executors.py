"""Where a campaign's matches run: a local process pool (default, one match per core) or a Dask cluster, behind one
interface. Each yields ``(task, record)`` as matches finish; the record never depends on which one ran it.

- :class:`SerialExecutor`: in the calling process, one match after the other (debugging, the SITL fleet).
- :class:`ProcessPoolExecutor`: ``concurrent.futures`` with spawned workers (no state inherited from the caller),
  one match per worker at a time. A worker that dies (killed, out of memory) breaks the pool: the pool is rebuilt and
  the unfinished matches are submitted again; a match still unfinished when the pool broke ``max_broken`` times (2)
  is recorded as an error. Workers ignore SIGINT: Ctrl-C reaches the campaign, which stops them.
- :class:`DaskExecutor`: ``--dask tcp://host:8786`` joins a running scheduler (start its workers with
  ``--nthreads 1``: a match is CPU-bound and single-threaded), ``--dask local[:N]`` starts a ``LocalCluster`` of
  N worker processes with one thread each on loopback. An error a worker raises outside the match (it died, the task
  could not be unpickled) becomes that match's error record.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import math
import multiprocessing
import os
import signal
import traceback
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Protocol

from sitl_peg.campaign.worker import MatchTask, base_row, run_task
from sitl_peg.orchestrator.processes import shutdown_process_pool

TaskFn = Callable[[MatchTask], dict[str, Any]]


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def error_record(task: MatchTask, exc: BaseException | str) -> dict[str, Any]:
    """The record of a match that failed outside :func:`run_task` (its worker died, ...)."""
    text = exc if isinstance(exc, str) else f"{type(exc).__name__}: {exc}"
    row = {**base_row(task), "status": "error", "error": text, "wall_duration_s": math.nan, "cpu_s": math.nan}
    if isinstance(exc, BaseException):
        row["traceback"] = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)[-6:])
    return {"match_id": task.key.id, "match": row, "games": [], "error": text}


def _ignore_sigint() -> None:
    """Pool workers leave Ctrl-C to the campaign, which stops them (a match is never half-recorded)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class MatchExecutor(Protocol):
    name: str
    workers: int

    def run(self, tasks: Sequence[MatchTask]) -> Iterator[tuple[MatchTask, dict[str, Any]]]: ...
    def close(self) -> None: ...


class SerialExecutor:
    name = "serial"

    def __init__(self, fn: TaskFn = run_task) -> None:
        self.workers = 1
        self.fn = fn

    def run(self, tasks: Sequence[MatchTask]) -> Iterator[tuple[MatchTask, dict[str, Any]]]:
        for t in tasks:
            try:
                yield t, self.fn(t)
            except Exception as exc:  # noqa: BLE001
                yield t, error_record(t, exc)

    def close(self) -> None:
        pass


class ProcessPoolExecutor:
    name = "pool"

    def __init__(self, workers: int | None = None, fn: TaskFn = run_task, max_broken: int = 2) -> None:
        self.workers = workers or default_workers()
        self.fn = fn
        self.max_broken = max_broken
        self._pool: cf.ProcessPoolExecutor | None = None

    def _new_pool(self) -> cf.ProcessPoolExecutor:
        self._pool = cf.ProcessPoolExecutor(max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"),
                                            initializer=_ignore_sigint)  # fmt: skip
        return self._pool

    def run(self, tasks: Sequence[MatchTask]) -> Iterator[tuple[MatchTask, dict[str, Any]]]:
        todo = list(tasks)
        broken_count: dict[str, int] = {}
        while todo:
            pool = self._new_pool()
            futures = {pool.submit(self.fn, t): t for t in todo}
            todo = []
            for fut in cf.as_completed(futures):
                t = futures[fut]
                try:
                    yield t, fut.result()
                except cf.process.BrokenProcessPool as exc:
                    n = broken_count[t.key.id] = broken_count.get(t.key.id, 0) + 1
                    if n >= self.max_broken:
                        yield t, error_record(t, f"worker process died ({exc}) in {n} attempts")
                    else:
                        todo.append(t)
                except Exception as exc:  # noqa: BLE001
                    yield t, error_record(t, exc)
            self._shutdown()

    def _shutdown(self) -> None:
        pool, self._pool = self._pool, None
        if pool is None:
            return
        shutdown_process_pool(pool, join_s=5.0)

    def close(self) -> None:
        self._shutdown()


def parse_dask_address(address: str) -> tuple[str, int | None]:
    """``local`` / ``local:N`` -> ("local", N or None); anything else is a scheduler address."""
    if address == "local":
        return "local", None
    if address.startswith("local:"):
        n = address.split(":", 1)[1]
        if not n.isdigit() or int(n) < 1:
            raise ValueError(f"--dask local:N needs N >= 1 workers, got {address!r}")
        return "local", int(n)
    if "://" not in address:
        raise ValueError(f"--dask: expected tcp://host:port or local[:N], got {address!r}")
    return address, None


class DaskExecutor:
    name = "dask"

    def __init__(self, address: str, workers: int | None = None, fn: TaskFn = run_task) -> None:
        from distributed import Client, LocalCluster

        target, n = parse_dask_address(address)
        self.fn = fn
        self.address = address
        self._cluster: Any = None
        if target == "local":
            self.workers = n or workers or default_workers()
            self._cluster = LocalCluster(
                n_workers=self.workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                dashboard_address=None, silence_logs=logging.ERROR,
            )  # fmt: skip
            self.client = Client(self._cluster)
        else:
            self.client = Client(target)
            info = self.client.scheduler_info()
            self.workers = sum(int(w.get("nthreads", 1)) for w in info.get("workers", {}).values()) or 1

    def run(self, tasks: Sequence[MatchTask]) -> Iterator[tuple[MatchTask, dict[str, Any]]]:
        from distributed import as_completed

        futures = {}
        for t in tasks:
            fut = self.client.submit(self.fn, t, key=f"sitl-peg-match-{t.campaign}-{t.key.id}-{os.getpid()}", pure=False)
            futures[fut.key] = (fut, t)
        for fut in as_completed([f for f, _ in futures.values()]):
            t = futures[fut.key][1]
            if fut.status == "error":
                yield t, error_record(t, fut.exception())
            else:
                try:
                    yield t, fut.result()
                except Exception as exc:  # noqa: BLE001
                    yield t, error_record(t, exc)
            fut.release()

    def close(self) -> None:
        try:
            self.client.close()
        finally:
            if self._cluster is not None:
                self._cluster.close()


def make_executor(kind: str = "pool", *, workers: int | None = None, dask: str | None = None,
                  fn: TaskFn = run_task) -> MatchExecutor:  # fmt: skip
    if dask is not None:
        return DaskExecutor(dask, workers, fn)
    if kind == "serial":
        return SerialExecutor(fn)
    if kind == "pool":
        return ProcessPoolExecutor(workers, fn)
    raise ValueError(f"executor must be pool or serial (or --dask ADDRESS), got {kind!r}")
