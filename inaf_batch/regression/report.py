"""The pure half of a regression: per-sequence figures gathered from the outcomes, the KITTI-style
aggregate, the comparison with a baseline (typed deltas and verdicts), regression.json and
regression.md. No I/O beyond reading a baseline file; nothing here runs a pipeline."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

from inaf_batch.errors import InputError
from inaf_batch.regression.tasks import SequenceOutcome

# Lower is better for these, and they decide the gate.
GATED_METRICS = ("t_err_pct", "r_err_deg_per_100m", "ate_rmse_m")
# Reported beside them, never gated: wall-clock speed is too noisy (machine load, what the
# cache held) for a nightly gate to fail on.
REPORTED_METRICS = ("fps",)


class Verdict(str, Enum):
    OK = "ok"  # within the tolerance
    BETTER = "better"  # lower than the baseline by more than the tolerance
    WORSE = "worse"  # higher than the baseline by more than the tolerance: fails the gate
    MISSING = "missing"  # the baseline has a value, this run none (e.g. the path got too short): fails
    NEW = "new"  # no baseline value to compare with
    UNDEFINED = "n/a"  # neither has a value (a path under 100 m has no t_err)
    INFO = "info"  # a reported-only metric

    @property
    def fails(self) -> bool:
        return self in (Verdict.WORSE, Verdict.MISSING)


@dataclass(frozen=True)
class MetricDelta:
    sequence: str
    metric: str
    baseline: float | None
    current: float | None
    verdict: Verdict

    @property
    def delta(self) -> float | None:
        if self.baseline is None or self.current is None:
            return None
        return self.current - self.baseline

    @property
    def relative(self) -> float | None:
        """(current - baseline) / baseline; inf when the baseline is 0 and the value is not."""
        if self.delta is None:
            return None
        if self.baseline == 0:
            return 0.0 if self.delta == 0 else math.copysign(math.inf, self.delta)
        return self.delta / abs(self.baseline)


@dataclass(frozen=True)
class Comparison:
    tolerance: float
    deltas: tuple[MetricDelta, ...]
    not_run: tuple[str, ...]  # baseline sequences this run has no result for (failed or not asked)
    new: tuple[str, ...]  # sequences of this run the baseline lacks

    @property
    def failures(self) -> tuple[MetricDelta, ...]:
        return tuple(d for d in self.deltas if d.verdict.fails)

    @property
    def passed(self) -> bool:
        return not self.failures


def judge(baseline: float | None, current: float | None, tolerance: float) -> Verdict:
    """The verdict on a lower-is-better metric. A value exactly at baseline * (1 + tolerance)
    passes (compared with a relative slack of 1e-9, so 1.05 against 1.0 at 5 % is not failed
    by float rounding)."""
    if baseline is None:
        return Verdict.UNDEFINED if current is None else Verdict.NEW
    if current is None:
        return Verdict.MISSING
    upper = baseline * (1.0 + tolerance)
    if current > upper and not math.isclose(current, upper, rel_tol=1e-9, abs_tol=0.0):
        return Verdict.WORSE
    lower = baseline * (1.0 - tolerance)
    if current < lower and not math.isclose(current, lower, rel_tol=1e-9, abs_tol=0.0):
        return Verdict.BETTER
    return Verdict.OK


def compare(
    current: Mapping[str, Mapping[str, Any]],
    baseline: Mapping[str, Mapping[str, Any]],
    tolerance: float,
    gated: Sequence[str] = GATED_METRICS,
    reported: Sequence[str] = REPORTED_METRICS,
) -> Comparison:
    """Every (sequence, metric) of `current` against `baseline` (both: sequence -> metric -> value)."""
    if not tolerance >= 0:
        raise ValueError(f"tolerance must be >= 0, got {tolerance}")
    deltas = []
    for sequence in sorted(current):
        now, before = current[sequence], baseline.get(sequence, {})
        for metric in gated:
            b, c = _number(before.get(metric)), _number(now.get(metric))
            deltas.append(MetricDelta(sequence, metric, b, c, judge(b, c, tolerance)))
        for metric in reported:
            b, c = _number(before.get(metric)), _number(now.get(metric))
            deltas.append(MetricDelta(sequence, metric, b, c, Verdict.INFO))
    return Comparison(
        tolerance=tolerance,
        deltas=tuple(deltas),
        not_run=tuple(sorted(set(baseline) - set(current))),
        new=tuple(sorted(set(current) - set(baseline))),
    )


def _number(value: Any) -> float | None:
    if value is None or isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value) if math.isfinite(value) else None


# --- gathering ---------------------------------------------------------------------------------


def sequence_entry(outcome: SequenceOutcome) -> dict[str, Any]:
    """One sequence in regression.json."""
    if not outcome.ok:
        return {"status": "failed", "error": outcome.error, "wall_s": round(outcome.wall_s, 3), "host": outcome.host}
    return {
        "status": "ok",
        **{k: v for k, v in outcome.metrics.items() if k != "per_length"},
        "fps": outcome.fps,
        "pipeline_fps": outcome.pipeline_fps,
        "wall_s": round(outcome.wall_s, 3),
        "cached_stages": f"{outcome.cached_stages}/{outcome.stages}",
        "host": outcome.host,
        "out": outcome.sequence,  # DIR/NN/, as written by the worker
        "per_length": outcome.metrics.get("per_length", {}),
    }


def combined_per_length(entries: Iterable[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per segment length, the mean over the segments of every sequence (the leaderboard's
    overall curves)."""
    sums: dict[str, list[float]] = {}
    for entry in entries:
        for length, v in (entry.get("per_length") or {}).items():
            n, t, r = v.get("segments") or 0, _number(v.get("t_err_pct")), _number(v.get("r_err_deg_per_100m"))
            if n and t is not None and r is not None:
                acc = sums.setdefault(str(length), [0.0, 0.0, 0.0])
                acc[0] += n
                acc[1] += n * t
                acc[2] += n * r
    return {k: {"segments": int(n), "t_err_pct": t / n, "r_err_deg_per_100m": r / n} for k, (n, t, r) in sorted(sums.items(), key=lambda kv: int(kv[0]))}


def aggregate(sequences: Mapping[str, Mapping[str, Any]], wall_s: float) -> dict[str, Any]:
    """Over the sequences that ran: t_err / r_err weighted by segments (the devkit's overall
    figure: the mean over all segments of all sequences), plain means of ATE and RPE, totals."""
    ok = [e for e in sequences.values() if e.get("status") == "ok"]
    segmented = [e for e in ok if e.get("segments") and _number(e.get("t_err_pct")) is not None]
    segments = sum(e["segments"] for e in segmented)

    def weighted(key: str) -> float | None:
        return sum(e["segments"] * e[key] for e in segmented) / segments if segments else None

    def mean(key: str) -> float | None:
        values = [v for v in (_number(e.get(key)) for e in ok) if v is not None]
        return sum(values) / len(values) if values else None

    frames = sum(int(e.get("frames") or 0) for e in ok)
    return {
        "t_err_pct": weighted("t_err_pct"),
        "r_err_deg_per_100m": weighted("r_err_deg_per_100m"),
        "weighting": "t_err / r_err: mean over all segments of all sequences (weighted by segments, as the KITTI devkit); the rest: plain mean over sequences",
        "t_err_pct_mean_of_sequences": mean("t_err_pct"),
        "ate_rmse_m": mean("ate_rmse_m"),
        "rpe_trans_m": mean("rpe_trans_m"),
        "rpe_rot_deg": mean("rpe_rot_deg"),
        "segments": segments,
        "sequences_ok": len(ok),
        "sequences_failed": len(sequences) - len(ok),
        "frames": frames,
        "path_length_m": sum(float(e.get("path_length_m") or 0.0) for e in ok),
        "wall_s": round(wall_s, 3),
        "fps": round(frames / wall_s, 3) if wall_s > 0 else None,
        "per_length": combined_per_length(ok),
    }


def comparison_json(comparison: Comparison, baseline: Baseline) -> dict[str, Any]:
    deltas: dict[str, dict[str, Any]] = {}
    for d in comparison.deltas:
        deltas.setdefault(d.sequence, {})[d.metric] = {
            "baseline": d.baseline, "current": d.current, "delta": d.delta,
            "relative": _finite_or_text(d.relative), "verdict": d.verdict.value,
        }
    return {
        "file": str(baseline.path),
        "pipeline": baseline.pipeline,
        "tolerance": comparison.tolerance,
        "gated": list(GATED_METRICS),
        "passed": comparison.passed,
        "failures": [f"{d.sequence} {d.metric}" for d in comparison.failures],
        "not_run": list(comparison.not_run),
        "new": list(comparison.new),
        "deltas": deltas,
    }


def _finite_or_text(value: float | None) -> float | str | None:
    return value if value is None or math.isfinite(value) else ("inf" if value > 0 else "-inf")  # JSON has no inf


# --- baseline files ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Baseline:
    path: Path
    sequences: dict[str, dict[str, Any]]  # sequence -> metrics, the sequences that ran there
    pipeline: str | None


def load_baseline(path: Path) -> Baseline:
    """A baseline file: a regression.json, or one written by --update-baseline (the same thing)."""
    try:
        document = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InputError(path, "no such baseline file (--update-baseline writes one)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read the baseline: {exc}") from None
    except json.JSONDecodeError as exc:
        raise InputError(path, f"not valid JSON: {exc.msg}", line=exc.lineno) from None
    sequences = document.get("sequences") if isinstance(document, dict) else None
    if not isinstance(sequences, dict) or not all(isinstance(v, dict) for v in sequences.values()):
        raise InputError(path, "not a baseline: needs a 'sequences' object of sequence -> metrics (as regression.json has)")
    for sequence, metrics in sequences.items():
        for metric in GATED_METRICS + REPORTED_METRICS:
            value = metrics.get(metric)
            if value is not None and _number(value) is None:
                raise InputError(path, f"sequences.{sequence}.{metric} is {value!r}, not a number or null")
    ran = {str(k): v for k, v in sequences.items() if v.get("status", "ok") == "ok"}
    pipeline = document.get("pipeline")
    return Baseline(Path(path), ran, pipeline if isinstance(pipeline, str) else None)


# --- Markdown ----------------------------------------------------------------------------------


def _cell(value: Any, digits: int = 4) -> str:
    number = _number(value)
    if number is None:
        return "n/a"
    return str(int(number)) if isinstance(value, int) else f"{number:.{digits}f}"


def _percent(value: float | None) -> str:
    if value is None:
        return "n/a"
    return f"{value * 100:+.1f} %" if math.isfinite(value) else ("+inf %" if value > 0 else "-inf %")


def describe_delta(d: MetricDelta) -> str:
    """'04 t_err_pct: 0.2400 against 0.1200 (+0.1200, +100.0 %)'."""
    if d.verdict is Verdict.MISSING:
        return f"{d.sequence} {d.metric}: no value in this run, the baseline has {_cell(d.baseline)}"
    return f"{d.sequence} {d.metric}: {_cell(d.current)} against {_cell(d.baseline)} ({d.delta:+.4f}, {_percent(d.relative)})"


def markdown(document: Mapping[str, Any], comparison: Comparison | None, plots: Mapping[str, Sequence[str]]) -> str:
    """regression.md: the verdict first (what failed and by how much), then the tables."""
    sequences = document["sequences"]
    lines = [f"# Regression: pipeline `{document['pipeline']}` on {', '.join(sequences) or 'no sequence'}", ""]
    lines += [f"Executor {document['executor']['kind']}, frames {document['frames'] or 'all'}, "
              f"overrides {', '.join(document['overrides']) or 'none'}; {_versions_line(document['versions'])}.", ""]
    lines += _verdict_lines(document, comparison)
    lines += ["## Sequences", "", "| sequence | status | t_err (%) | r_err (deg/100 m) | ATE (m) | RPE (m/frame) | segments | frames | path (m) | frames/s | wall (s) | cached |",
              "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, e in sequences.items():
        if e["status"] != "ok":
            lines.append(f"| {name} | **failed** | | | | | | | | | {_cell(e['wall_s'], 1)} | |")
            continue
        lines.append(f"| {name} | ok | {_cell(e['t_err_pct'])} | {_cell(e['r_err_deg_per_100m'])} | {_cell(e['ate_rmse_m'])} | {_cell(e['rpe_trans_m'])} "
                     f"| {_cell(e['segments'])} | {_cell(e['frames'])} | {_cell(e['path_length_m'], 1)} | {_cell(e['fps'], 2)} | {_cell(e['wall_s'], 1)} | {e['cached_stages']} |")
    a = document["aggregate"]
    lines += ["", "## Aggregate", "", f"t_err {_cell(a['t_err_pct'])} %, r_err {_cell(a['r_err_deg_per_100m'])} deg/100 m "
              f"(the mean over all {a['segments']} segments of all sequences, as the KITTI devkit's); ATE {_cell(a['ate_rmse_m'])} m "
              f"(mean over sequences); {a['frames']} frames, {_cell(a['path_length_m'], 1)} m in {_cell(a['wall_s'], 1)} s "
              f"({_cell(a['fps'], 2)} frames/s over the whole run).", ""]
    if comparison is not None:
        lines += _delta_table(comparison)
    lines += _plot_lines(plots)
    return "\n".join(lines) + "\n"


def _versions_line(versions: Mapping[str, str]) -> str:
    return ", ".join(f"{k} {v}" for k, v in versions.items())


def _verdict_lines(document: Mapping[str, Any], comparison: Comparison | None) -> list[str]:
    failed = {k: e["error"] for k, e in document["sequences"].items() if e["status"] != "ok"}
    lines = []
    if comparison is None:
        lines += ["## Gate: none (no --baseline)", ""]
    else:
        state = "PASSED" if comparison.passed else "FAILED"
        if document.get("update_baseline"):
            state += ", not enforced: --update-baseline"
        lines += [f"## Gate: {state} (tolerance {comparison.tolerance * 100:g} %, relative, on {', '.join(GATED_METRICS)}; frames/s reported only)", ""]
        lines += [f"- **worse**: {describe_delta(d)}, over the {comparison.tolerance * 100:g} % allowed" for d in comparison.failures]
        if comparison.not_run:
            lines.append(f"- in the baseline but without a result here: {', '.join(comparison.not_run)}")
        if comparison.new:
            lines.append(f"- not in the baseline (nothing to compare): {', '.join(comparison.new)}")
        baseline_pipeline = document.get("baseline", {}).get("pipeline")
        if baseline_pipeline and baseline_pipeline != document["pipeline"]:
            lines.append(f"- the baseline was made with pipeline `{baseline_pipeline}`")
        if lines[-1]:
            lines.append("")
    if document.get("baseline_written"):
        lines += [f"Baseline written: `{document['baseline_written']}`.", ""]
    elif document.get("baseline_not_updated"):
        lines += [f"Baseline **not** updated: {document['baseline_not_updated']}.", ""]
    if failed:
        lines += [f"## Failed sequences ({len(failed)})", ""] + [f"- **{k}**: {v}" for k, v in failed.items()] + [""]
    return lines


def _delta_table(comparison: Comparison) -> list[str]:
    lines = ["## Against the baseline", "", "| sequence | metric | baseline | current | delta | relative | verdict |", "|---|---|---:|---:|---:|---:|---|"]
    for d in comparison.deltas:
        delta = "n/a" if d.delta is None else f"{d.delta:+.4f}"
        verdict = f"**{d.verdict.value}**" if d.verdict.fails else d.verdict.value
        lines.append(f"| {d.sequence} | {d.metric} | {_cell(d.baseline)} | {_cell(d.current)} | {delta} | {_percent(d.relative)} | {verdict} |")
    return lines + [""]


def _plot_lines(plots: Mapping[str, Sequence[str]]) -> list[str]:
    if not plots:
        return []
    lines = ["## Plots", ""]
    for name, files in plots.items():
        lines += [f"![{name}]({f})" for f in files]
    return lines + [""]
