"""The paper's Table I on held-out drives: KITTI t_err / r_err of `icp`, `icp_qe`, `dl_pe` and
`direct`, and, on the ten real KITTI scans, how far each learned pipeline departs from `icp`.

    .venv/bin/python benchmarks/bench_learned.py --data KITTI_ROOT --sequences 09,10 [--weights DIR]

`--data` is a KITTI root of drives never trained on (e.g. `inaf-batch simulate --trajectory
kitti:09 --seed 2 ...`); `--weights` a folder with icp_qe.pt, dl_pe.pt and direct.pt (default:
the shipped ones). Writes a Markdown table to stdout and `--json` if given.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

import inaf_batch
from inaf_batch.ablation import weights_overrides
from inaf_batch.train.odometry import parse_sequences

REAL = Path(__file__).resolve().parent.parent / "tests/data/kitti_real_00_f01-10"
PIPELINES = ("icp", "icp_qe", "dl_pe", "direct", "attention", "inaf")
PAPER = {"icp_qe": (6.31, 6.83), "dl_pe": (5.85, 3.86), "direct": (2.81, 1.82)}  # test set, direct with loop closure


def run(pipeline: str, root: Path, sequence: str, weights: Path | None, cache: Path, out: Path) -> dict:
    started = time.perf_counter()
    result = inaf_batch.run(root, sequence=sequence, pipeline=pipeline, out=out / f"{pipeline}-{sequence}", cache_dir=cache,
                            overrides=weights_overrides(pipeline, weights))
    metrics = dict(result.metrics or {})
    metrics["wall_s"] = time.perf_counter() - started
    return metrics


def positions(out: Path) -> np.ndarray:
    rows = np.loadtxt(out / "trajectory_kitti.txt").reshape(-1, 3, 4)
    return rows[:, :, 3]


def departure(xyz: np.ndarray, icp_xyz: np.ndarray) -> dict[str, float]:
    """The largest distance between two trajectories' positions, in metres and as a share of
    `icp`'s path."""
    path = float(np.linalg.norm(np.diff(icp_xyz, axis=0), axis=1).sum())
    largest = float(np.linalg.norm(xyz - icp_xyz, axis=1).max())
    return {"path_m": path, "max_departure_m": largest, "departure_pct_of_path": 100 * largest / path}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--sequences", default="09,10")
    parser.add_argument("--weights", type=Path)
    parser.add_argument("--cache-dir", type=Path)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        cache = args.cache_dir or Path(tmp) / "cache"
        out = Path(tmp)
        table: dict[str, dict[str, dict]] = {p: {} for p in PIPELINES}
        for sequence in parse_sequences(args.sequences):
            for pipeline in PIPELINES:
                table[pipeline][sequence] = run(pipeline, args.data, sequence, args.weights, cache, out)
        real: dict[str, dict] = {}
        icp_xyz = None
        for pipeline in PIPELINES:
            run(pipeline, REAL, "00", args.weights, cache, out / "real")
            xyz = positions(out / "real" / f"{pipeline}-00")
            if pipeline == "icp":
                icp_xyz = xyz
                continue
            real[pipeline] = departure(xyz, icp_xyz) | {"mean_step_m": float(np.linalg.norm(np.diff(xyz, axis=0), axis=1).mean())}
    lines = ["| pipeline | " + " | ".join(f"{s} t_err % / r_err deg/100m / ATE m" for s in table["icp"]) + " | mean t_err / r_err | paper (test) |",
             "|---" * (len(table["icp"]) + 3) + "|"]
    for pipeline, per in table.items():
        cells = [f"{m['t_err_pct']:.3f} / {m['r_err_deg_per_100m']:.3f} / {m['ate_rmse_m']:.3f}" for m in per.values()]
        mean_t = np.mean([m["t_err_pct"] for m in per.values()])
        mean_r = np.mean([m["r_err_deg_per_100m"] for m in per.values()])
        paper = PAPER.get(pipeline)
        lines.append(f"| {pipeline} | " + " | ".join(cells) + f" | {mean_t:.3f} / {mean_r:.3f} | {'%.2f / %.2f' % paper if paper else '-'} |")
    lines += ["", "Real KITTI 00 frames 1-10, learned against `icp`:", "", "| pipeline | max departure (m) | % of path | mean step (m) |", "|---|---|---|---|"]
    for pipeline, r in real.items():
        lines.append(f"| {pipeline} | {r['max_departure_m']:.3f} | {r['departure_pct_of_path']:.1f} | {r['mean_step_m']:.3f} |")
    print("\n".join(lines))
    if args.json:
        args.json.write_text(json.dumps({"table": table, "real": real}, indent=2, default=float))


if __name__ == "__main__":
    main()
