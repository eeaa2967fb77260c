"""Stages and the runner that plans, keys, reuses and computes them.

A stage is a pure function of its upstream entries, its config section and (for ingest) the
source: it writes one table of its declared schema. Its key hashes all of that and the code that
computes it (see code_digest), so a changed setting or a changed function recomputes that stage
and the ones after it, and nothing before.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import pyarrow as pa

from inaf_batch.cache import CacheEntry, CacheStore, EntryWriter
from inaf_batch.code_digest import code_digest
from inaf_batch.config import Pipeline, build_section, stable_hash
from inaf_batch.errors import ConfigError, InputError
from inaf_batch.schemas import TableSchema, load_schema
from inaf_batch.sources.base import Source
from inaf_batch.streaming_handoff import StreamedInput, join_upstream, run_upstream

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


_REGISTRY: dict[str, Stage] = {}


def register(stage: Stage) -> Stage:
    _REGISTRY[stage.name] = stage
    return stage


def registry() -> dict[str, Stage]:
    import inaf_batch.stages  # noqa: F401  (registers every stage on import)

    return dict(_REGISTRY)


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


def ordered_stages(pipeline: Pipeline) -> list[Stage]:
    """The pipeline's stages, checked to exist and to come after their inputs."""
    stages = registry()
    seen: set[str] = set()
    ordered = []
    for name in pipeline.stages:
        if name not in stages:
            raise ConfigError(pipeline.path, f"unknown stage '{name}' (known: {', '.join(sorted(stages))})")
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
    source: Source,
    store: CacheStore,
    overrides: Iterable[tuple[str, str, Any]] = (),
    extra_key: dict[str, str] | None = None,
) -> list[PlannedStage]:
    """Resolve every stage's config and key, in order, and see which are already cached."""
    stages = ordered_stages(pipeline)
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


def run(
    planned: list[PlannedStage],
    source: Source,
    store: CacheStore,
    selection: Selection = Selection(),
    progress: ProgressFn = no_progress,
    on_stage: Callable[[StageRecord], None] | None = None,
) -> tuple[list[StageRecord], dict[str, CacheEntry]]:
    """Compute what is not cached (or is forced), in order; return a record per stage visited."""
    visit, forced = _wanted(planned, selection)
    upstream_only: set[str] = set()
    if selection.only is not None:
        index = [p.stage.name for p in planned].index(selection.only)
        upstream_only = {p.stage.name for p in planned[:index]}
    entries: dict[str, CacheEntry] = {}
    records: list[StageRecord] = []

    def reuse(item: PlannedStage) -> CacheEntry | None:
        entry = None if item.stage.name in forced else store.lookup(item.stage.name, item.key)
        if entry is None and item.stage.name in upstream_only:
            raise InputError(f"stage '{item.stage.name}'", f"is not cached, so --only {selection.only} cannot run; run without --only first")
        return entry

    def done(item: PlannedStage, entry: CacheEntry, cached: bool, started: float, seconds: float | None = None) -> None:
        entries[item.stage.name] = entry
        if not cached:
            release_free_memory()
        record = StageRecord(
            name=item.stage.name,
            key=item.key,
            cached=cached,
            seconds=round(time.perf_counter() - started if seconds is None else seconds, 6),
            rows=entry.rows,
            compute_seconds=float(entry.manifest.get("seconds", 0.0)),
            wait_seconds=float(entry.manifest.get("wait_seconds", 0.0)),
            peak_rss_mib=peak_rss_mib(),
        )
        records.append(record)
        if on_stage is not None:
            on_stage(record)

    position = 0
    while position < len(visit):
        item = visit[position]
        partner = visit[position + 1] if position + 1 < len(visit) else None
        started = time.perf_counter()
        with store.lock(item.stage.name, item.key):
            entry = reuse(item)
            if entry is not None:
                done(item, entry, True, started)
                position += 1
                continue
            if partner is not None and item.stage.streams and item.stage.name in partner.stage.inputs + partner.stage.optional_inputs:
                with store.lock(partner.stage.name, partner.key):
                    if reuse(partner) is None:
                        upstream, downstream = _compute_streamed(item, partner, entries, source, store, progress)
                        upstream_wall = float(upstream.manifest["seconds"]) + float(upstream.manifest["wait_seconds"])
                        done(item, upstream, False, started, seconds=upstream_wall)
                        done(partner, downstream, False, started)
                        position += 2
                        continue
            done(item, _compute(item, entries, source, store, progress), False, started)
            position += 1
    return records, entries


def _compute(
    item: PlannedStage,
    entries: dict[str, Any],
    source: Source,
    store: CacheStore,
    progress: ProgressFn,
    listener: Callable[[Any], None] | None = None,
    waited: Callable[[], float] = lambda: 0.0,
) -> CacheEntry:
    """Run one stage into a new entry. The manifest's `seconds` are the stage's own compute time:
    its wall time less `waited()`, the part it spent blocked on a streamed partner (a reader
    waiting for rows, a writer waiting for its reader to take them), which is `wait_seconds`."""
    stage = item.stage
    started = time.perf_counter()
    with store.writer(stage.name, item.key, stage.table_schema) as writer:
        writer.listener = listener
        context = StageContext(
            config=item.config,
            inputs={name: entries[name] for name in stage.inputs + stage.optional_inputs if name in entries},
            source=source,
            output=writer,
            progress=progress,
        )
        stage.compute(context)
        wait = min(waited(), time.perf_counter() - started)
        return writer.commit(seconds=max(0.0, time.perf_counter() - started - wait), wait_seconds=wait)


def _compute_streamed(
    upstream: PlannedStage,
    downstream: PlannedStage,
    entries: dict[str, CacheEntry],
    source: Source,
    store: CacheStore,
    progress: ProgressFn,
) -> tuple[CacheEntry, CacheEntry]:
    """The upstream stage on a thread, its reader here on the row groups as they are written."""
    streamed = StreamedInput(upstream.stage.name, rows=len(source.frame_ids))
    future, pool = run_upstream(
        lambda: _compute(upstream, entries, source, store, no_progress, listener=streamed.publish, waited=lambda: streamed.writer_waited_s),
        streamed,
    )
    inputs: dict[str, Any] = {**entries, upstream.stage.name: streamed}
    try:
        downstream_entry = _compute(downstream, inputs, source, store, progress, waited=lambda: streamed.reader_waited_s)
    except BaseException:
        join_upstream(future, pool, streamed, downstream_failed=True)  # the upstream's own error wins
        raise
    upstream_entry = join_upstream(future, pool, streamed, downstream_failed=False)
    return upstream_entry, downstream_entry
