"""Stages and the runner that plans, keys, reuses and computes them.

A stage is a pure function of its upstream entries, its config section and (for ingest) the
source: it writes one table of its declared schema. Its key hashes all of that and the code that
computes it (see code_digest), so a changed setting or a changed function recomputes that stage
and the ones after it, and nothing before.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import dataclasses
import os
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Any

import pyarrow as pa

from inaf_batch.engine.cache import CacheEntry, CacheStore, EntryWriter
from inaf_batch.engine.code_digest import code_digest, remembered_in
from inaf_batch.engine.config import Pipeline, build_section, stable_hash
from inaf_batch.errors import ConfigError, InputError
from inaf_batch.engine.schemas import TableSchema, load_schema
from inaf_batch.sources.base import Source
from inaf_batch.engine.streaming_handoff import compute_together

ProgressFn = Callable[[Iterable[Any], int, str], Iterator[Any]]


def no_progress(items: Iterable[Any], total: int, label: str) -> Iterator[Any]:
    yield from items


@dataclass
class StageContext:
    """What a stage's compute function gets: nothing about keys, locks or files."""

    config: Any
    inputs: dict[str, CacheEntry]
    source: Source
    output: EntryWriter
    progress: ProgressFn = no_progress


@dataclass(frozen=True)
class Stage:
    name: str
    version: int
    inputs: tuple[str, ...]
    config_type: type
    schema: str
    compute: Callable[[StageContext], None]
    reads_source: bool = False  # its key includes the source's fingerprint
    streams: bool = False  # a stage reading this one may start before it is committed
    doc: str = ""
    optional_inputs: tuple[str, ...] = ()  # read when the pipeline has them (a branch of the model)
    key_extra: Callable[[Any], str | None] | None = None  # e.g. the hash of the weights the config names

    def inputs_in(self, names: Iterable[str]) -> tuple[str, ...]:
        """The inputs it reads in a pipeline of stages ``names``: the required ones and the
        optional ones present."""
        present = set(names)
        return self.inputs + tuple(n for n in self.optional_inputs if n in present)

    @property
    def table_schema(self) -> TableSchema:
        return load_schema(self.schema)


@dataclass(frozen=True)
class PlannedStage:
    stage: Stage
    config: Any
    key: str
    cached: bool


@dataclass(frozen=True)
class StageRecord:
    name: str
    key: str
    cached: bool
    seconds: float
    rows: int
    compute_seconds: float  # what computing it took when it was computed, cached or not now
    wait_seconds: float = 0.0  # of its wall time then, what it spent blocked on a streamed partner
    peak_rss_mib: float | None = None  # the process's peak resident set when it was done in this run


@dataclass(frozen=True)
class Selection:
    """Which stages to (re)compute: at most one of only / from_stage / until, plus forced ones."""

    only: str | None = None
    from_stage: str | None = None
    until: str | None = None
    force: tuple[str, ...] = field(default_factory=tuple)

    def check(self, names: tuple[str, ...]) -> None:
        chosen = [v for v in (self.only, self.from_stage, self.until) if v is not None]
        if len(chosen) > 1:
            raise ConfigError("--only/--from/--until", "use at most one of them")
        for name in [*chosen, *self.force]:
            if name not in names:
                raise ConfigError(f"stage '{name}'", f"is not in this pipeline (stages: {', '.join(names)})")


def ordered_stages(pipeline: Pipeline, stages: Mapping[str, Stage]) -> list[Stage]:
    """The pipeline's stages, found in the registry ``stages`` and checked to come after their inputs."""
    seen: set[str] = set()
    ordered = []
    for name in pipeline.stages:
        if name not in stages:
            raise ConfigError(pipeline.path, f"unknown stage '{name}' (known: {', '.join(sorted(stages))})")
        if name in seen:
            raise ConfigError(pipeline.path, f"stage '{name}' is listed twice")
        stage = stages[name]
        missing = [i for i in stage.inputs if i not in seen]
        if missing:
            raise ConfigError(pipeline.path, f"stage '{name}' needs {', '.join(missing)} before it")
        late = [i for i in stage.optional_inputs if i in pipeline.stages and i not in seen]
        if late:
            raise ConfigError(pipeline.path, f"stage '{name}' reads {', '.join(late)}: list it before '{name}'")
        seen.add(name)
        ordered.append(stage)
    unknown = set(pipeline.sections) - set(stages)
    if unknown:
        raise ConfigError(pipeline.path, f"settings for unknown stage(s): {', '.join(sorted(unknown))}")
    return ordered


def split_overrides(overrides: Iterable[tuple[str, str, Any]], stage_names: Iterable[str]) -> dict[str, dict[str, Any]]:
    by_section: dict[str, dict[str, Any]] = {}
    names = set(stage_names)
    for section, key, value in overrides:
        if section not in names:
            raise ConfigError("--set", f"no stage '{section}' in this pipeline (stages: {', '.join(sorted(names))})")
        by_section.setdefault(section, {})[key] = value
    return by_section


def plan(
    pipeline: Pipeline,
    stages: Mapping[str, Stage],
    source: Source,
    store: CacheStore,
    overrides: Iterable[tuple[str, str, Any]] = (),
    extra_key: dict[str, str] | None = None,
) -> list[PlannedStage]:
    """Resolve every stage's config and key, in order, and see which are already cached."""
    with remembered_in(store.root / CODE_MEMO_FILE):
        return _plan(pipeline, stages, source, store, overrides, extra_key)


# Beside the stage folders: the code digests' parse results, by each file's bytes (see code_digest).
CODE_MEMO_FILE = "code-digests.json"


def _plan(
    pipeline: Pipeline,
    registry: Mapping[str, Stage],
    source: Source,
    store: CacheStore,
    overrides: Iterable[tuple[str, str, Any]],
    extra_key: dict[str, str] | None,
) -> list[PlannedStage]:
    stages = ordered_stages(pipeline, registry)
    by_section = split_overrides(overrides, (s.name for s in stages))
    keys: dict[str, str] = {}
    planned = []
    fingerprint = source.fingerprint()
    names = [s.name for s in stages]
    for stage in stages:
        config = build_section(stage.name, stage.config_type, pipeline.sections.get(stage.name, {}), by_section.get(stage.name, {}))
        parts = {
            "stage": stage.name,
            "version": stage.version,
            "schema": stage.schema,
            "columns": str(stage.table_schema.arrow),
            "code": stage_code_digest(stage, source),
            "config": config,
            "inputs": {name: keys[name] for name in stage.inputs_in(names)},
            "source": fingerprint if stage.reads_source else None,
            "extra": (extra_key or {}).get(stage.name),
        }
        if stage.key_extra is not None:
            # keyed by the weights' digest, not by the name or path that found them: two names
            # of the same tensors share entries
            parts["weights"] = stage.key_extra(config)
            if dataclasses.is_dataclass(config) and any(f.name == "weights" for f in dataclasses.fields(config)):
                parts["config"] = dataclasses.replace(config, weights="")
        key = stable_hash(parts)[:32]
        keys[stage.name] = key
        planned.append(PlannedStage(stage, config, key, cached=store.contains(stage.name, key)))
    return planned


def release_free_memory() -> None:
    """Hands the heap that a finished stage freed back to the system (glibc's malloc_trim, and
    Arrow's pool, whose mimalloc keeps a read's pages): a stage's buffers fragment the heap, and
    without it each stage starts from the last one's high-water mark, so the run's peak grows with
    the number of stages and the drive's length."""
    pa.default_memory_pool().release_unused()
    global _MALLOC_TRIM
    if _MALLOC_TRIM is None:
        try:
            _MALLOC_TRIM = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
        except (OSError, AttributeError):
            _MALLOC_TRIM = False
    if _MALLOC_TRIM:
        _MALLOC_TRIM(0)


_MALLOC_TRIM: Any = None


def peak_rss_mib() -> float | None:
    """The process's peak resident set so far (VmHWM), MiB; None where /proc does not say. Read
    after each stage, without resetting it (that would also reset what a parent's wait4 reports),
    so the stage whose record first shows a higher figure is the one that raised the peak."""
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return round(int(line.split()[1]) / 1024.0, 1)
    except OSError:
        return None
    return None


def stage_code_digest(stage: Stage, source: Source) -> str:
    """The digest of the code that computes the stage: its module and every project module it
    imports; for a stage that reads the source, the source reader's too."""
    roots = (stage.compute.__module__,) + ((type(source).__module__,) if stage.reads_source else ())
    return code_digest(roots)


def _wanted(planned: list[PlannedStage], selection: Selection) -> tuple[list[PlannedStage], set[str]]:
    """The stages to visit and the ones to recompute even when cached."""
    names = tuple(p.stage.name for p in planned)
    selection.check(names)
    forced = set(selection.force)
    visit = planned
    if selection.until is not None:
        visit = planned[: names.index(selection.until) + 1]
    if selection.from_stage is not None:
        forced |= set(names[names.index(selection.from_stage) :])
    if selection.only is not None:
        forced.add(selection.only)
    return visit, forced


def default_lanes() -> int:
    """How many stages (or streaming groups) run at once: one per core this process may use."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def run(
    planned: list[PlannedStage],
    source: Source,
    store: CacheStore,
    selection: Selection = Selection(),
    progress: ProgressFn = no_progress,
    on_stage: Callable[[StageRecord], None] | None = None,
    lanes: int | None = None,
) -> tuple[list[StageRecord], dict[str, CacheEntry]]:
    """Compute what is not cached (or is forced); return a record per stage visited, in pipeline
    order. Stages whose inputs are ready run at once, `lanes` at a time (see `_Runner`)."""
    visit, forced = _wanted(planned, selection)
    upstream_only: set[str] = set()
    if selection.only is not None:
        index = [p.stage.name for p in planned].index(selection.only)
        upstream_only = {p.stage.name for p in planned[:index]}
    with one_blas_thread():
        return _Runner(visit, forced, upstream_only, selection, lanes or default_lanes(), source, store, progress, on_stage).run()


@contextlib.contextmanager
def one_blas_thread() -> Iterator[None]:
    """numpy's and scipy's OpenBLAS on one thread while the stages run: the lanes are the run's
    parallelism, a stage a core, and a BLAS call's own threads only wait, spinning, for cores the
    other stages hold (in single cold runs on 2 cores and 500 simulated frames, with two BLAS
    threads fusion took 9.5 s instead of 6.8 s and ICP 35.7 s instead of 31.8 s). The caller's
    limits come back after the run."""
    import scipy.spatial  # noqa: F401 - loads scipy's OpenBLAS, so that the limit reaches it too
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield


class Interrupted(BaseException):
    """Raised inside a running stage once the run has been interrupted (Ctrl-C)."""


@dataclass
class _Task:
    """A stage, or a streaming stage with the readers that start with it (see `_Runner._task`)."""

    members: list[PlannedStage]
    upstream_of: dict[str, str]


class _Runner:
    """Runs the visited stages as their inputs become ready, in pipeline order among the ready
    ones, `lanes` tasks at a time, each on a thread; the records and callbacks stay on the calling
    thread. A task is one stage, or a stage that streams (ingest, range_image) together with the
    pending stages that can read it as it is written, and theirs in turn: ingest, icp_qe,
    range_image and dl_pe run as one task, so the learned branch is computed beside ICP. With one
    lane, a streaming stage starts with its first reader only (a pair), and nothing runs beside it.

    Stages are pure functions of their inputs, so running them at once changes no byte (the two
    torch stages, which set torch's process-wide thread count while they run, never meet: fusion
    reads dl_pe). After a failure no task starts; the running ones end, and what
    they compute is committed. On Ctrl-C the running stages stop at their next scan."""

    def __init__(self, visit: list[PlannedStage], forced: set[str], upstream_only: set[str], selection: Selection, lanes: int,
                 source: Source, store: CacheStore, progress: ProgressFn, on_stage: Callable[[StageRecord], None] | None) -> None:
        self.visit, self.forced, self.upstream_only, self.selection, self.lanes = visit, forced, upstream_only, selection, lanes
        self.source, self.store, self.progress, self.on_stage = source, store, progress, on_stage
        self.names = [p.stage.name for p in visit]
        self.pending = list(visit)
        self.entries: dict[str, CacheEntry] = {}
        self.records: dict[str, StageRecord] = {}
        self.interrupted = threading.Event()

    def run(self) -> tuple[list[StageRecord], dict[str, CacheEntry]]:
        lanes = self.lanes
        self._check_only()
        running: dict[Future, _Task] = {}
        failure: BaseException | None = None
        with ThreadPoolExecutor(max_workers=lanes, thread_name_prefix="lane") as pool:
            try:
                while self.pending or running:
                    while failure is None and len(running) < lanes and (task := self._task()) is not None:
                        running[pool.submit(self._run_task, task)] = task
                    if not running:
                        break
                    finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
                    for future in sorted(finished, key=lambda f: self.names.index(running[f].members[0].stage.name)):
                        running.pop(future)
                        try:
                            results = future.result()
                        except BaseException as exc:  # noqa: BLE001 - the first failure is raised once the rest end
                            failure = failure or exc
                            continue
                        for item, entry, cached, seconds in results:
                            self._done(item, entry, cached, seconds)
            except BaseException:  # Ctrl-C while waiting: stop the running stages, then raise
                self.interrupted.set()
                raise
        if failure is not None:
            raise failure
        return [self.records[n] for n in self.names if n in self.records], self.entries

    def _check_only(self) -> None:
        """--only X reads every stage before X from the cache: refused before anything is computed."""
        for item in self.visit:
            if item.stage.name in self.upstream_only and (item.stage.name in self.forced or not self.store.contains(item.stage.name, item.key)):
                raise self._not_cached_for_only(item)

    def _task(self) -> _Task | None:
        """The first pending stage whose inputs are all done, with the readers that stream it."""
        for item in self.pending:
            if self._ready(item, set()):
                members, upstream_of = [item], {}
                for candidate in list(self.pending):
                    if self.lanes == 1 and len(members) == 2:
                        break  # one lane: a stage streams to one reader at most, as a pair
                    streamed = [m.stage.name for m in members if m.stage.streams and m.stage.name in self._inputs(candidate)]
                    if candidate is not item and len(streamed) == 1 and self._ready(candidate, {streamed[0]}):
                        members.append(candidate)
                        upstream_of[candidate.stage.name] = streamed[0]
                for member in members:
                    self.pending.remove(member)
                return _Task(members, upstream_of)
        return None

    def _inputs(self, item: PlannedStage) -> tuple[str, ...]:
        return item.stage.inputs_in(self.names)

    def _ready(self, item: PlannedStage, streamed: set[str]) -> bool:
        return all(name in self.entries or name in streamed for name in self._inputs(item))

    def _run_task(self, task: _Task) -> list[tuple[PlannedStage, CacheEntry, bool, float]]:
        """Looks every member up under its key's lock (taken in pipeline order, as every run takes
        them; a cached member's is released at once, its files stay open), computes the missing
        ones together and returns (stage, entry, cached, seconds)."""
        found: dict[str, CacheEntry] = {}
        looked_up: dict[str, float] = {}
        with contextlib.ExitStack() as held:
            for item in task.members:
                started = time.perf_counter()
                with contextlib.ExitStack() as lock:
                    lock.enter_context(self.store.lock(item.stage.name, item.key))
                    entry = self._reuse(item)
                    if entry is None:
                        held.enter_context(lock.pop_all())  # kept until the member is committed
                if entry is not None:
                    found[item.stage.name] = entry
                    looked_up[item.stage.name] = time.perf_counter() - started
            missing = [m for m in task.members if m.stage.name not in found]
            computed = self._compute(missing, {r: u for r, u in task.upstream_of.items() if u not in found}, found)
        results = []
        for item in task.members:
            name = item.stage.name
            if name in found:
                results.append((item, found[name], True, looked_up[name]))
            else:
                entry = computed[name]
                results.append((item, entry, False, float(entry.manifest["seconds"]) + float(entry.manifest["wait_seconds"])))
        return results

    def _reuse(self, item: PlannedStage) -> CacheEntry | None:
        entry = None if item.stage.name in self.forced else self.store.lookup(item.stage.name, item.key)
        if entry is None and item.stage.name in self.upstream_only:  # gone (or damaged) since _check_only
            raise self._not_cached_for_only(item)
        return entry

    def _not_cached_for_only(self, item: PlannedStage) -> InputError:
        return InputError(f"stage '{item.stage.name}'", f"is not cached, so --only {self.selection.only} cannot run; run without --only first")

    def _compute(self, items: list[PlannedStage], upstream_of: dict[str, str], found: dict[str, CacheEntry]) -> dict[str, CacheEntry]:
        if not items:
            return {}
        committed = {**self.entries, **found}
        by_name = {item.stage.name: item for item in items}
        upstreams = {u for r, u in upstream_of.items() if r in by_name}

        def one(name: str, streamed: dict[str, Any], attach: Callable[[EntryWriter], None], waited: Callable[[], float]) -> CacheEntry:
            # a stage streaming to readers shows no bar of its own: theirs say how far it is
            progress = no_progress if name in upstreams else self.progress
            return _compute(by_name[name], {**committed, **streamed}, self.source, self.store,
                            self._interruptible(progress), attach=attach, waited=waited)

        if len(items) == 1:
            return {items[0].stage.name: one(items[0].stage.name, {}, lambda writer: None, lambda: 0.0)}
        return compute_together([item.stage.name for item in items], upstream_of, len(self.source.frame_ids), one)

    def _interruptible(self, progress: ProgressFn) -> ProgressFn:
        def wrapped(items: Iterable[Any], total: int, label: str) -> Iterator[Any]:
            inner = progress(items, total, label)
            try:
                for value in inner:
                    if self.interrupted.is_set():
                        raise Interrupted(label)
                    yield value
            finally:  # now, not when collected: a prefetch thread under them stops with the stage
                for iterator in (inner, items):
                    close = getattr(iterator, "close", None)
                    if close is not None:
                        close()

        return wrapped

    def _done(self, item: PlannedStage, entry: CacheEntry, cached: bool, seconds: float) -> None:
        self.entries[item.stage.name] = entry
        if not cached:
            release_free_memory()
        record = StageRecord(
            name=item.stage.name,
            key=item.key,
            cached=cached,
            seconds=round(seconds, 6),
            rows=entry.rows,
            compute_seconds=float(entry.manifest.get("seconds", 0.0)),
            wait_seconds=float(entry.manifest.get("wait_seconds", 0.0)),
            peak_rss_mib=peak_rss_mib(),
        )
        self.records[item.stage.name] = record
        if self.on_stage is not None:
            self.on_stage(record)


def _compute(
    item: PlannedStage,
    entries: dict[str, Any],
    source: Source,
    store: CacheStore,
    progress: ProgressFn,
    attach: Callable[[EntryWriter], None] = lambda writer: None,
    waited: Callable[[], float] = lambda: 0.0,
) -> CacheEntry:
    """Run one stage into a new entry. The manifest's `seconds` are the stage's own compute time:
    its wall time less `waited()`, the part it spent blocked on a streamed partner (a reader
    waiting for rows, a writer waiting for its readers to take them), which is `wait_seconds`."""
    stage = item.stage
    started = time.perf_counter()
    with store.writer(stage.name, item.key, stage.table_schema) as writer:
        attach(writer)
        context = StageContext(
            config=item.config,
            inputs={name: entries[name] for name in stage.inputs + stage.optional_inputs if name in entries},
            source=source,
            output=writer,
            progress=progress,
        )
        stage.compute(context)
        wait_s = min(waited(), time.perf_counter() - started)
        return writer.commit(seconds=max(0.0, time.perf_counter() - started - wait_s), wait_seconds=wait_s)
