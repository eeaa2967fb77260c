"""`inaf-batch regress` from Python: check the request, run every sequence on an executor, gather,
compare with the baseline, write regression.json, regression.md and the plots, and decide the exit
code (0 pass, 1 a gated metric got worse or a sequence failed). Bad input raises InputError
before anything runs."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from inaf_batch.engine.config import names_a_file
from inaf_batch.errors import InputError
from inaf_batch.io import atomic
from inaf_batch.regression import report
from inaf_batch.regression.executors import Executor
from inaf_batch.regression.plots import write_plots
from inaf_batch.regression.tasks import SequenceOutcome, SequenceTask

EXIT_PASSED = 0
EXIT_FAILED = 1


@dataclass(frozen=True)
class RegressionRequest:
    kitti_root: Path
    sequences: tuple[str, ...]
    pipeline: str
    out: Path
    frames: str | None = None
    overrides: tuple[str, ...] = ()
    cache_dir: Path | None = None
    baseline: Path | None = None
    tolerance: float = 0.05
    update_baseline: bool = False


@dataclass(frozen=True)
class RegressionReport:
    document: dict[str, Any]  # what regression.json holds
    comparison: report.Comparison | None
    failed_sequences: tuple[str, ...]
    baseline_written: Path | None
    exit_code: int
    files: tuple[Path, ...] = field(default_factory=tuple)

    @property
    def summary(self) -> str:
        """A few lines for the terminal: the verdict and where the report is."""
        lines = []
        if self.failed_sequences:
            lines.append(f"failed sequences: {', '.join(self.failed_sequences)}")
        if self.comparison is not None:
            lines.append(f"gate {'passed' if self.comparison.passed else 'FAILED'} (tolerance {self.comparison.tolerance * 100:g} %)")
            lines += [f"  worse: {report.describe_delta(d)}" for d in self.comparison.failures]
        if self.baseline_written is not None:
            lines.append(f"baseline written: {self.baseline_written}")
        elif self.document.get("baseline_not_updated"):
            lines.append(f"baseline NOT updated: {self.document['baseline_not_updated']}")
        a = self.document["aggregate"]
        t_err = "n/a" if a["t_err_pct"] is None else f"{a['t_err_pct']:.3f} %"
        lines.append(f"aggregate t_err {t_err} over {a['segments']} segments, {a['frames']} frames in {a['wall_s']:.1f} s")
        lines.append(f"report: {' '.join(str(f) for f in self.files)}")
        return "\n".join(lines)


def parse_sequences(text: str) -> tuple[str, ...]:
    """'00-10', '04,06' or '00-02,05' -> ('00', '01', ...), in order, without repeats."""
    found: list[str] = []
    for part in (p.strip() for p in text.split(",")):
        low, _, high = part.partition("-")
        try:
            a, b = int(low), int(high or low)
        except ValueError:
            raise InputError("--sequences", f"'{text}' is not a list of sequences like 00-10, 04,06 or 00-02,05") from None
        if a < 0 or b < a:
            raise InputError("--sequences", f"'{part}' is not a range from low to high")
        found += [f"{i:02d}" for i in range(a, b + 1) if f"{i:02d}" not in found]
    return tuple(found)


def check_request(request: RegressionRequest) -> tuple[RegressionRequest, report.Baseline | None]:
    """Every check that can fail before a sequence runs (exit 2), and the paths made absolute so
    workers with another working directory (Ray's) find them."""
    root = Path(request.kitti_root)
    if not root.is_dir():
        raise InputError(root, "no such KITTI root folder")
    if not (root / "sequences").is_dir():
        raise InputError(root, "not a KITTI odometry root (no sequences/ folder)")
    if not request.sequences:
        raise InputError("--sequences", "no sequences given")
    if not request.tolerance >= 0:
        raise InputError("--tolerance", f"{request.tolerance}: needs a relative tolerance >= 0 (0.05 is 5 %)")
    if request.update_baseline and request.baseline is None:
        raise InputError("--update-baseline", "needs --baseline FILE: the file to write")
    _check_frames(request.frames)
    _check_pipeline(request.pipeline, request.overrides)
    baseline = None
    if request.baseline is not None and (Path(request.baseline).is_file() or not request.update_baseline):
        baseline = report.load_baseline(Path(request.baseline))
    from inaf_batch.engine.cache import default_cache_dir

    pipeline = request.pipeline
    if names_a_file(pipeline):
        pipeline = str(Path(pipeline).resolve())
    resolved = replace(
        request,
        kitti_root=root.resolve(),
        out=Path(request.out).resolve(),
        cache_dir=Path(request.cache_dir if request.cache_dir is not None else default_cache_dir()).resolve(),
        baseline=None if request.baseline is None else Path(request.baseline),
        overrides=tuple(request.overrides),
        pipeline=pipeline,
    )
    return resolved, baseline


def _check_frames(frames: str | None) -> None:
    from inaf_batch.sources.base import FrameSelection

    try:
        FrameSelection.parse(frames)
    except ValueError as exc:
        raise InputError("--frames", str(exc)) from None


def _check_pipeline(pipeline: str, overrides: tuple[str, ...]) -> None:
    """The pipeline file and every --set against the stages' config sections, without a source:
    a typo fails here once instead of in every sequence."""
    from inaf_batch.engine import dag
    from inaf_batch.engine.config import build_section, load_pipeline, parse_override
    from inaf_batch.stages import STAGES

    resolved = load_pipeline(pipeline)
    stages = dag.ordered_stages(resolved, STAGES)
    by_section = dag.split_overrides([parse_override(text) for text in overrides], (s.name for s in stages))
    if "metrics" not in resolved.stages:
        raise InputError(resolved.path, "has no metrics stage: a regression needs the metrics")
    for stage in stages:
        build_section(stage.name, stage.config_type, resolved.sections.get(stage.name, {}), by_section.get(stage.name, {}))


def run_regression(request: RegressionRequest, executor: Executor, progress: Callable[[str], None] = lambda _: None) -> RegressionReport:
    request, baseline = check_request(request)
    tasks = [SequenceTask(kitti_root=request.kitti_root, sequence=s, pipeline=request.pipeline, out=request.out / s,
                          cache_dir=request.cache_dir, frames=request.frames, overrides=request.overrides)  # type: ignore[arg-type]
             for s in request.sequences]
    started = time.perf_counter()
    with executor:  # starting or reaching Ray may still fail on bad input: nothing written before
        request.out.mkdir(parents=True, exist_ok=True)
        outcomes = executor.run(tasks, on_done=lambda outcome: progress(_progress_line(outcome)))
    wall = time.perf_counter() - started
    return _conclude(request, baseline, executor, outcomes, wall)


def _progress_line(outcome: SequenceOutcome) -> str:
    if not outcome.ok:
        return f"{outcome.sequence}: FAILED: {outcome.error}"
    m = outcome.metrics
    t_err = "n/a" if m.get("t_err_pct") is None else f"{m['t_err_pct']:.3f} %"
    ate = "n/a" if m.get("ate_rmse_m") is None else f"{m['ate_rmse_m']:.4f} m"
    return f"{outcome.sequence}: t_err {t_err}, ATE {ate}, {m['frames']} frames in {outcome.wall_s:.1f} s on {outcome.host}"


def _conclude(request: RegressionRequest, baseline: report.Baseline | None, executor: Executor,
              outcomes: list[SequenceOutcome], wall: float) -> RegressionReport:
    sequences = {o.sequence: report.sequence_entry(o) for o in outcomes}
    document: dict[str, Any] = {
        "pipeline": request.pipeline,
        "kitti_root": str(request.kitti_root),
        "frames": request.frames,
        "overrides": list(request.overrides),
        "executor": executor.describe(),
        "update_baseline": request.update_baseline,
        "versions": _versions(executor, outcomes),
        "sequences": sequences,
        "aggregate": report.aggregate(sequences, wall),
    }
    comparison = None
    if baseline is not None:
        current = {k: v for k, v in sequences.items() if v["status"] == "ok"}
        comparison = report.compare(current, baseline.sequences, request.tolerance)
        document["baseline"] = report.comparison_json(comparison, baseline)
    failed = tuple(o.sequence for o in outcomes if not o.ok)
    gate_failed = comparison is not None and not comparison.passed and not request.update_baseline
    exit_code = EXIT_FAILED if failed or gate_failed else EXIT_PASSED
    document["exit_code"] = exit_code
    written = _update_baseline(request, document, failed)
    plots = write_plots(request.out, outcomes, document["aggregate"]["per_length"])
    files = (request.out / "regression.json", request.out / "regression.md")
    atomic.write_text(files[0], json.dumps(document, indent=2) + "\n")
    atomic.write_text(files[1], report.markdown(document, comparison, plots))
    return RegressionReport(document, comparison, failed, written, exit_code, files)


def _update_baseline(request: RegressionRequest, document: dict[str, Any], failed: tuple[str, ...]) -> Path | None:
    """--update-baseline writes this run as the baseline, unless a sequence failed: a baseline
    without it would quietly stop gating that sequence."""
    if not request.update_baseline or request.baseline is None:
        return None
    if failed:
        document["baseline_not_updated"] = f"sequence(s) {', '.join(failed)} failed"
        return None
    baseline = {k: v for k, v in document.items() if k not in ("baseline", "exit_code", "update_baseline")}
    request.baseline.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_text(request.baseline, json.dumps(baseline, indent=2) + "\n")
    document["baseline_written"] = str(request.baseline)
    return request.baseline


def _versions(executor: Executor, outcomes: list[SequenceOutcome]) -> dict[str, str]:
    """The driver's versions (and Ray's); a worker whose packages differ is named, as that would
    make a cluster's numbers incomparable."""
    from inaf_batch.export import versions

    found = versions()
    version = getattr(executor, "version", lambda: None)()
    if version:
        found["ray"] = version
    for outcome in outcomes:
        differ = {k: v for k, v in outcome.versions.items() if found.get(k) != v}
        if differ:
            found[f"worker {outcome.sequence} ({outcome.host})"] = ", ".join(f"{k} {v}" for k, v in differ.items())
    return found


