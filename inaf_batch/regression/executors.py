"""Where the sequence tasks run: a local process pool, or Ray (one task per sequence, on a cluster
or on a Ray started for the run). Both return every task's outcome in the tasks' order and call
`on_done` as each finishes; scheduling is the pool's or Ray's, never ours."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any, Protocol

from inaf_batch.errors import InputError
from inaf_batch.regression.tasks import SequenceOutcome, SequenceTask, run_sequence

OnDone = Callable[[SequenceOutcome], None]
RAY_HINT = "Ray is not installed: pip install 'inaf-batch[ray]' (or pip install ray)"
# Thread pools read these at import: one thread per worker process, as Ray does for a 1-CPU task,
# so N workers on N cores do not fight (and local and Ray timings compare).
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


class Executor(Protocol):
    kind: str

    def __enter__(self) -> Executor: ...

    def __exit__(self, *exc: object) -> None: ...

    def run(self, tasks: Sequence[SequenceTask], on_done: OnDone) -> list[SequenceOutcome]: ...

    def describe(self) -> dict[str, Any]: ...


def make_executor(kind: str, *, address: str | None = None, jobs: int | None = None, retries: int = 2) -> Executor:
    if jobs is not None and jobs < 1:
        raise InputError("--jobs", f"{jobs}: needs at least 1")
    if kind == "local":
        if address is not None:
            raise InputError("--address", "only applies to --executor ray")
        return LocalExecutor(jobs)
    if kind == "ray":
        return RayExecutor(address=address, jobs=jobs, retries=retries)
    raise InputError("--executor", f"'{kind}' is not one of local, ray")


def _ordered(tasks: Sequence[SequenceTask], outcomes: dict[str, SequenceOutcome]) -> list[SequenceOutcome]:
    return [outcomes[t.sequence] for t in tasks]


def _one_thread_per_worker() -> None:
    for name in _THREAD_VARIABLES:
        os.environ.setdefault(name, "1")


class LocalExecutor:
    """A process pool on this machine, `jobs` sequences at a time (default: one per core)."""

    kind = "local"

    def __init__(self, jobs: int | None = None) -> None:
        self.jobs = jobs or os.cpu_count() or 1

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, "jobs": self.jobs}

    def run(self, tasks: Sequence[SequenceTask], on_done: OnDone) -> list[SequenceOutcome]:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # spawn: the driver may hold threads (BLAS, torch, Ray) that a forked child would inherit locked
        context = multiprocessing.get_context("spawn")
        outcomes: dict[str, SequenceOutcome] = {}
        with ProcessPoolExecutor(max_workers=min(self.jobs, len(tasks)) or 1, mp_context=context, initializer=_one_thread_per_worker) as pool:
            futures = {pool.submit(run_sequence, task): task for task in tasks}
            for future in as_completed(futures):
                task = futures[future]
                try:
                    outcome = future.result()
                except Exception as exc:  # noqa: BLE001 - a worker killed (OOM) breaks the pool: report, go on
                    outcome = SequenceOutcome.failure(task, f"worker process failed: {type(exc).__name__}: {exc}")
                outcomes[task.sequence] = outcome
                on_done(outcome)
        return _ordered(tasks, outcomes)


class RayExecutor:
    """One Ray task per sequence. With `address`, on that cluster (`auto`: the one `ray start`
    made on this machine); otherwise on a Ray started for the run with `jobs` CPUs and shut down
    after it. A Ray this process is already connected to (a notebook, a test) is used as it is."""

    kind = "ray"

    def __init__(self, address: str | None = None, jobs: int | None = None, retries: int = 2) -> None:
        self.address = address
        self.jobs = jobs
        self.retries = retries
        self._initialised = False  # this process's Ray connection is ours: disconnect (and stop a Ray we started) after
        self._started_here = False
        self._connected: str | None = None  # the GCS address of the Ray in use
        self._ray: Any = None

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, "address": self._connected or self.address, "started_for_run": self._started_here,
                "cpus": (self.jobs or os.cpu_count()) if self._started_here else None, "task_retries": self.retries}

    def version(self) -> str | None:
        return None if self._ray is None else self._ray.__version__

    def __enter__(self) -> RayExecutor:
        ray = _import_ray()
        self._ray = ray
        if not ray.is_initialized():
            self._init(ray)
        self._connected = ray.get_runtime_context().gcs_address
        return self

    def _init(self, ray: Any) -> None:
        options: dict[str, Any] = {"include_dashboard": False, "logging_level": "WARNING"}
        if self.address is None:
            options |= {"address": "local", "num_cpus": self.jobs or os.cpu_count() or 1}
        else:
            _check_reachable(self.address)
            options["address"] = self.address
        try:
            ray.init(**options)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            where = self.address or "a local Ray"
            raise InputError("--address" if self.address else "--executor ray", f"cannot start or reach {where}: {exc}") from None
        self._initialised = True
        self._started_here = self.address is None

    def __exit__(self, *exc: object) -> None:
        if self._initialised:  # a cluster, or a Ray the caller had connected, stays up
            self._ray.shutdown()
            self._initialised = False

    def run(self, tasks: Sequence[SequenceTask], on_done: OnDone) -> list[SequenceOutcome]:
        ray = self._ray
        # max_retries: a worker or node that dies is retried; an exception in the sequence is not
        # (run_sequence reports it instead of raising, and it would fail the same way again)
        remote = ray.remote(num_cpus=1, max_retries=self.retries, retry_exceptions=False)(run_sequence)
        by_ref = {remote.remote(task): task for task in tasks}
        pending = list(by_ref)
        outcomes: dict[str, SequenceOutcome] = {}
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                task = by_ref[ref]
                try:
                    outcome = ray.get(ref)
                except ray.exceptions.RayError as exc:
                    first_line = next((line for line in str(exc).splitlines() if line.strip()), "")  # Ray's own text runs to a page
                    outcome = SequenceOutcome.failure(task, f"Ray task failed ({self.retries} retries): {type(exc).__name__}: {first_line}")
                outcomes[task.sequence] = outcome
                on_done(outcome)
        return _ordered(tasks, outcomes)


def _check_reachable(address: str) -> None:
    """A HOST:PORT that takes no connection fails here at once: Ray itself retries a wrong
    address for minutes before it gives up."""
    host, _, port = address.rpartition(":")
    if "://" in address or not host or not port.isdigit():
        return  # auto, ray://... : Ray's to resolve
    import socket

    try:
        socket.create_connection((host, int(port)), timeout=10).close()
    except OSError as exc:
        raise InputError("--address", f"cannot reach a Ray head at {address}: {exc.strerror or exc}") from None


def _import_ray() -> Any:
    # Ray reports usage to its servers unless told not to; a batch job has no business on the net
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
    except ImportError:
        raise InputError("--executor ray", RAY_HINT) from None
    return ray
