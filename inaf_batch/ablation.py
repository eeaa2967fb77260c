"""The paper's ablation (Tables I and II) on held-out drives: every pipeline on the same scans,
their KITTI errors side by side with the paper's own numbers, as Markdown and JSON.

The stage cache makes this cheap: ICP, range images and the CNN's features are computed once per
drive and shared by every pipeline that reads them."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from inaf_batch import api
from inaf_batch.engine.config import load_pipeline, with_loop_closure


@dataclass(frozen=True)
class Variant:
    label: str
    pipeline: str
    overrides: tuple[tuple[str, Any], ...] = ()
    paper: tuple[float, float] | None = None  # the paper's test-set (09, 10) t_err %, r_err deg/100 m
    paper_note: str = ""
    loop_closure: bool = False  # Scan Context loops and the gtsam pose graph after the odometry


def _both(label: str, pipeline: str, overrides: tuple[tuple[str, Any], ...] = (), *,
          without: tuple[float, float] | None = None, with_lc: tuple[float, float] | None = None) -> tuple[Variant, Variant]:
    """The method without and with loop closure, each beside the paper's figure for that setting."""
    return (Variant(label, pipeline, overrides, without, "without loop closure" if without else ""),
            Variant(f"{label} + LC", pipeline, overrides, with_lc, "with loop closure" if with_lc else "", loop_closure=True))


VARIANTS = (
    *_both("ICP", "icp", without=(101.23, 31.32)),
    *_both("ICP-QE", "icp_qe", with_lc=(6.31, 6.83)),
    *_both("DL-PE", "dl_pe", with_lc=(5.85, 3.86)),
    *_both("direct", "direct", with_lc=(2.81, 1.82)),
    *_both("attention", "attention", with_lc=(2.73, 1.41)),
    *_both("INAF, no adaptation", "inaf", (("fusion.adapt", False),)),
    *_both("INAF", "inaf", (("fusion.adapt", True),), without=(5.72, 2.01), with_lc=(2.26, 0.92)),
)


def weights_overrides(pipeline: str, weights: Path | None) -> dict[str, str]:
    """``--set`` values that point a learned pipeline at ``weights/PIPELINE.pt`` (none for
    ``icp``, or without a folder: the shipped checkpoints)."""
    if weights is None or pipeline == "icp":
        return {}
    path = str(weights / f"{pipeline}.pt")
    return {"fusion.weights": path} | ({"dl_pe.weights": path} if pipeline != "icp_qe" else {})


def _overrides(variant: Variant, weights: Path | None) -> dict[str, Any]:
    return dict(variant.overrides) | weights_overrides(variant.pipeline, weights)


def ablate(data: Path, sequences: list[str], out: Path, *, weights: Path | None = None, cache_dir: Path | None = None,
           frames: str | None = None, progress: Callable[[str], None] = lambda _: None) -> dict[str, Any]:
    """Run every variant on every sequence; write ``ablation.json`` and ``ablation.md`` to ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    rows: dict[str, dict[str, Any]] = {}
    for variant in VARIANTS:
        per: dict[str, Any] = {}
        for sequence in sequences:
            progress(f"{variant.label} on {sequence}")
            pipeline = with_loop_closure(load_pipeline(variant.pipeline), variant.loop_closure)
            result = api.run(data, sequence=sequence, pipeline=pipeline, out=out / "runs" / f"{pipeline.name}-{sequence}-{len(rows)}",
                             cache_dir=cache_dir, overrides=_overrides(variant, weights), frames=frames)
            metrics = result.metrics or {}
            per[sequence] = {k: metrics.get(k) for k in ("t_err_pct", "r_err_deg_per_100m", "ate_rmse_m", "rpe_trans_m", "rpe_rot_deg", "fps")}
        rows[variant.label] = {"pipeline": variant.pipeline, "loop_closure": variant.loop_closure, "overrides": dict(variant.overrides), "sequences": per,
                               "mean": _mean(per), "paper": variant.paper, "paper_note": variant.paper_note}
    report = {"data": str(data), "sequences": sequences, "frames": frames, "rows": rows,
              "loop_closure": "rows marked + LC add the loops and backend stages (Scan Context, ICP verification, gtsam) after the odometry"}
    (out / "ablation.json").write_text(json.dumps(report, indent=2))
    (out / "ablation.md").write_text(markdown(report))
    return report


def _mean(per: dict[str, Any]) -> dict[str, float | None]:
    def avg(key: str) -> float | None:
        values = [m[key] for m in per.values() if m.get(key) is not None]
        return float(np.mean(values)) if values else None

    return {k: avg(k) for k in ("t_err_pct", "r_err_deg_per_100m", "ate_rmse_m", "fps")}


def _cell(value: float | None, digits: int = 3) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def markdown(report: dict[str, Any]) -> str:
    sequences = report["sequences"]
    head = "| method | pipeline | " + " | ".join(f"{s}: t_err % / r_err deg/100m" for s in sequences) + " | mean | ATE m (mean) | frames/s | paper (09-10) |"
    lines = [f"# Ablation on {', '.join(sequences)}", "", head, "|---" * (len(sequences) + 6) + "|"]
    for label, row in report["rows"].items():
        cells = [f"{_cell(m['t_err_pct'])} / {_cell(m['r_err_deg_per_100m'])}" for m in row["sequences"].values()]
        mean = row["mean"]
        paper = "-" if row["paper"] is None else f"{row['paper'][0]:.2f} / {row['paper'][1]:.2f}" + (f" ({row['paper_note']})" if row["paper_note"] else "")
        lines.append(f"| {label} | `{row['pipeline']}` | " + " | ".join(cells)
                     + f" | {_cell(mean['t_err_pct'])} / {_cell(mean['r_err_deg_per_100m'])} | {_cell(mean['ate_rmse_m'])} | {_cell(mean['fps'], 1)} | {paper} |")
    lines += ["", f"Loop closure: {report['loop_closure']}.", ""]
    return "\n".join(lines)
