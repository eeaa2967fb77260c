"""The library front door: what `inaf-batch run` and `inaf-batch stages` do, callable from Python.

    import inaf_batch
    result = inaf_batch.run("path/to/kitti", sequence="00", out="out/00")  # pipeline="inaf"
    print(result.metrics["t_err_pct"], [r.cached for r in result.records])
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from inaf_batch.engine import dag
from inaf_batch.engine.cache import CacheStore, default_cache_dir
from inaf_batch.engine.config import DEFAULT_PIPELINE, Pipeline, load_pipeline, parse_override
from inaf_batch.errors import InputError
from inaf_batch.export import export_run
from inaf_batch.sources.base import FrameSelection, Source
from inaf_batch.sources import detect
from inaf_batch.stages import STAGES



@dataclass(frozen=True)
class RunResult:
    out: Path
    records: list[dag.StageRecord]
    manifest: dict[str, Any]

    @property
    def metrics(self) -> dict[str, Any] | None:
        path = self.out / "metrics.json"
        if not path.is_file() or "metrics" not in self.manifest:
            return None
        import json

        return json.loads(path.read_text())


def open_source(
    input_path: str | Path | list[str | Path],
    sequence: str | None = None,
    frames: str | None = None,
    topic: str | None = None,
    gt_topic: str | None = None,
) -> Source:
    """The source behind a path (a KITTI root or sequence folder, an .mcap, one or several .bag
    files, a ROS 2 bag folder), checked so bad input fails before any work."""
    try:
        selection = FrameSelection.parse(frames)
    except ValueError as exc:
        raise InputError("--frames", str(exc)) from None
    source = detect.open_source(input_path, sequence=sequence, topic=topic, gt_topic=gt_topic, frames=selection)
    source.validate()
    return source


def _overrides(values: Iterable[str] | Mapping[str, Any]) -> list[tuple[str, str, Any]]:
    if isinstance(values, Mapping):
        return [(*dotted.split(".", 1), value) for dotted, value in values.items()]  # type: ignore[misc]
    return [parse_override(text) for text in values]


def plan_run(
    input_path: str | Path,
    *,
    sequence: str | None = None,
    pipeline: str | Pipeline = DEFAULT_PIPELINE,
    cache_dir: str | Path | None = None,
    overrides: Iterable[str] | Mapping[str, Any] = (),
    frames: str | None = None,
    topic: str | None = None,
    gt_topic: str | None = None,
) -> tuple[list[dag.PlannedStage], Source, CacheStore, Any]:
    source = open_source(input_path, sequence, frames, topic, gt_topic)
    store = CacheStore(cache_dir if cache_dir is not None else default_cache_dir())
    resolved = pipeline if isinstance(pipeline, Pipeline) else load_pipeline(pipeline)
    return dag.plan(resolved, STAGES, source, store, _overrides(overrides)), source, store, resolved


def run(
    input_path: str | Path,
    *,
    sequence: str | None = None,
    pipeline: str | Pipeline = DEFAULT_PIPELINE,
    out: str | Path = "inaf-out",
    cache_dir: str | Path | None = None,
    overrides: Iterable[str] | Mapping[str, Any] = (),
    frames: str | None = None,
    topic: str | None = None,
    gt_topic: str | None = None,
    only: str | None = None,
    from_stage: str | None = None,
    until: str | None = None,
    force: Iterable[str] = (),
    progress: dag.ProgressFn = dag.no_progress,
    on_stage: Any = None,
    lanes: int | None = None,
) -> RunResult:
    """Plan, compute what the cache lacks, and write the outputs into `out`. `lanes`: how many
    stages may be computed side by side (default one per core)."""
    planned, source, store, resolved = plan_run(
        input_path, sequence=sequence, pipeline=pipeline, cache_dir=cache_dir, overrides=overrides, frames=frames, topic=topic, gt_topic=gt_topic
    )
    selection = dag.Selection(only=only, from_stage=from_stage, until=until, force=tuple(force))
    started = time.perf_counter()
    records, entries = dag.run(planned, source, store, selection, progress=progress, on_stage=on_stage, lanes=lanes)
    context = {
        "stages_wall_s": round(time.perf_counter() - started, 3),
        "input": str(input_path),
        "source": source.name,
        **{key: getattr(source, key) for key in ("topic", "gt_topic") if getattr(source, key, None)},
        "pipeline": resolved.name,
        "frames": int(len(source.frame_ids)),
        "title": f"{source.name} · {resolved.name}",
    }
    manifest = export_run(Path(out), records, entries, context)
    return RunResult(out=Path(out), records=records, manifest=manifest)
