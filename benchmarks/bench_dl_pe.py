"""DL-PE on its own: the `dl_pe` pipeline's accuracy on held-out drives beside `icp`, its motion
while the car stands, how far it departs from `icp` on the real KITTI scans, and its inference
milliseconds a pair on one torch thread as the pipeline runs it (--threads to change), range image
included.

    .venv/bin/python benchmarks/bench_dl_pe.py --drive urban-09=ROOT:09 --drive tunnel=ROOT2:00 [--weights PT]

Each ``--drive`` is ``LABEL=KITTI_ROOT:SEQUENCE`` of a drive never trained or tuned on, with
ground truth. ``--weights`` is a dl_pe checkpoint (default: the shipped one). Standing frames are
those whose ground-truth motion is under 1 mm and 0.01 degrees. Goals (issue "DL-PE that sees
motion"): urban t_err <= 6 % and r_err <= 4 deg/100 m, tunnels t_err <= 10 %, at most 2 cm and
0.05 degrees a standing frame, about 25 ms a pair.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import inaf_batch
from inaf_batch.geometry import se3
from inaf_batch.geometry.range_image import project
from inaf_batch.nn.bundle import load_learned
from inaf_batch.nn.range_flow import RangeFlowEncoder
from inaf_batch.sources.kitti import read_bin
from inaf_batch.weights import resolve

from bench_inference import REAL, per_frame_ms  # noqa: E402 - the benchmarks folder is the script's own
from bench_learned import departure, positions  # noqa: E402

def kitti_poses(path: Path) -> np.ndarray:
    rows = np.loadtxt(path).reshape(-1, 3, 4)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3] = rows
    return poses


def standing_motion(trajectory: Path, ground_truth: Path) -> dict[str, float | int]:
    """Largest estimated motion (cm, deg) over the frames where the ground truth stands still."""
    est, gt = se3.relative_poses(kitti_poses(trajectory)), se3.relative_poses(kitti_poses(ground_truth))
    n = min(len(est), len(gt))
    est, gt = est[1:n], gt[1:n]
    angle = lambda T: np.degrees(np.arccos(np.clip((np.trace(T[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)))  # noqa: E731
    still = (np.linalg.norm(gt[:, :3, 3], axis=1) < 1e-3) & (angle(gt) < 0.01)
    if not still.any():
        return {"standing_frames": 0}
    moved = est[still]
    return {"standing_frames": int(still.sum()), "standing_max_cm": float(100 * np.linalg.norm(moved[:, :3, 3], axis=1).max()),
            "standing_max_deg": float(angle(moved).max())}


def _overrides(pipeline: str, weights: Path) -> dict[str, str]:
    return {} if pipeline == "icp" else {"dl_pe.weights": str(weights), "fusion.weights": str(weights)}


def accuracy(label: str, root: Path, sequence: str, weights: Path, work: Path) -> dict:
    row: dict = {"drive": label}
    for pipeline in ("icp", "dl_pe"):
        out = work / f"{label}-{pipeline}"
        started = time.perf_counter()
        result = inaf_batch.run(root, sequence=sequence, pipeline=pipeline, out=out, cache_dir=work / "cache",
                                overrides=_overrides(pipeline, weights))
        metrics = result.metrics or {}
        row[pipeline] = {"t_err_pct": metrics.get("t_err_pct"), "r_err_deg_per_100m": metrics.get("r_err_deg_per_100m"),
                         "wall_s": time.perf_counter() - started}
        if pipeline == "dl_pe":
            row[pipeline] |= standing_motion(out / "trajectory_kitti.txt", root / "poses" / f"{sequence}.txt")
    return row


def real_departure(weights: Path, work: Path) -> dict[str, float]:
    """How far `dl_pe` departs from `icp` on the real KITTI scans, as a share of `icp`'s path."""
    xyz = {}
    for pipeline in ("icp", "dl_pe"):
        inaf_batch.run(REAL, sequence="00", pipeline=pipeline, out=work / f"real-{pipeline}", cache_dir=work / "cache",
                       overrides=_overrides(pipeline, weights))
        xyz[pipeline] = positions(work / f"real-{pipeline}")
    return departure(xyz["dl_pe"], xyz["icp"])


def inference(weights: Path, repeat: int, threads: int = 1) -> dict[str, float]:
    """ms a pair on ``threads`` torch threads (the pipeline's dl_pe stage runs on one). The pipeline's cost: the range image, then the `dl_pe` stage's
    batches (its default of 4 pairs a call, each image described once), then the head. Beside it,
    a stream's latency: one new image's features and its match with the previous one's, alone."""
    from inaf_batch.stages.dl_pe import DlPeConfig

    torch.set_num_threads(threads)
    model = load_learned(weights)
    encoder = model.encoder
    if not isinstance(encoder, RangeFlowEncoder):
        raise SystemExit(f"{weights}: not a flow DL-PE checkpoint")
    pairs = DlPeConfig().batch_size
    scans = [read_bin(p) for p in sorted(REAL.glob("*.bin"))]
    images = torch.stack([torch.from_numpy(project(s, model.range_image).astype(np.float16)).float() for s in scans[: pairs + 1]])
    with torch.inference_mode():
        features = [encoder.describe(image[None]) for image in images[:2]]
        theta = encoder.match(images[:1], images[1:2], *features).theta
        parts = {
            "range image": per_frame_ms(lambda: project(scans[1], model.range_image), repeat),
            f"dl_pe stage, batches of {pairs} pairs": per_frame_ms(lambda: encoder.sequence(images), repeat) / pairs,
            "head": per_frame_ms(lambda: model.net(None, theta.view(1, 1, -1)), repeat),
        }
        latency = {
            "one pair alone: features of the new image": per_frame_ms(lambda: encoder.describe(images[1:2]), repeat),
            "one pair alone: matches and solve": per_frame_ms(lambda: encoder.match(images[:1], images[1:2], *features), repeat),
        }
    return parts | {"total": sum(parts.values())} | latency


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--drive", action="append", default=[], help="LABEL=KITTI_ROOT:SEQUENCE (repeatable)")
    parser.add_argument("--weights", type=Path, help="a dl_pe checkpoint [default: the shipped one]")
    parser.add_argument("--repeat", type=int, default=30)
    parser.add_argument("--threads", type=int, default=1, help="torch threads for the timing [default: 1, as the pipeline runs it]")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    weights = args.weights or resolve("dl_pe")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for spec in args.drive:
            label, _, rest = spec.partition("=")
            root, _, sequence = rest.rpartition(":")
            rows.append(accuracy(label, Path(root), sequence, weights, Path(tmp)))
        real = real_departure(weights, Path(tmp))
    timing = inference(weights, args.repeat, args.threads)
    lines = ["| drive | `icp` t_err % / r_err | `dl_pe` t_err % / r_err | standing frames | max motion standing |", "|---|---|---|---|---|"]
    for r in rows:
        i, d = r["icp"], r["dl_pe"]
        fmt = lambda m: f"{m['t_err_pct']:.2f} / {m['r_err_deg_per_100m']:.2f}" if m["t_err_pct"] is not None else "n/a"  # noqa: E731
        still = f"{d['standing_max_cm']:.2f} cm / {d['standing_max_deg']:.3f} deg" if d.get("standing_frames") else "-"
        lines.append(f"| {r['drive']} | {fmt(i)} | {fmt(d)} | {d.get('standing_frames', 0)} | {still} |")
    lines += ["", f"Real KITTI 00, frames 1-10: `dl_pe` departs from `icp` by at most {real['max_departure_m']:.3f} m, "
              f"{real['departure_pct_of_path']:.1f} % of the {real['path_m']:.1f} m path."]
    lines += ["", f"Inference, {args.threads} torch thread(s), median of {args.repeat} (ms a pair):", ""]
    lines += [f"- {name}: {ms:.2f}" for name, ms in timing.items()]
    print("\n".join(lines))
    if args.json:
        args.json.write_text(json.dumps({"drives": rows, "real_departure": real, "inference_ms": timing, "weights": str(weights)}, indent=2))


if __name__ == "__main__":
    main()
