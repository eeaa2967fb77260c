"""Throughput of every pipeline, cold (nothing cached), on one simulated drive, with each stage's
share, beside KISS-ICP on the same scans (goal: `inaf` at least 10 frames/s on 2 cores). `inaf` is
the default pipeline, loop closure and map included; `inaf_nolc` is its odometry alone.

    .venv/bin/python benchmarks/bench_pipelines.py [--frames 200] [--trajectory kitti:10] [--seed 2]

Each pipeline gets its own empty cache, so every stage it needs is computed; frames/s is frames
over the summed compute time of the stages, as `metrics.json` reports it.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import inaf_batch
from inaf_batch.engine.cache import CacheStore
from inaf_batch.engine.config import load_pipeline, with_loop_closure
from inaf_batch.simulate import simulate

PIPELINES = ("icp", "icp_qe", "direct", "attention", "inaf")


def stage_seconds(result, cache: Path) -> dict[str, float]:
    store = CacheStore(cache)
    return {r.name: float(store.lookup(r.name, r.key).manifest.get("seconds", 0.0)) for r in result.records}


def kiss_fps(root: Path, frames: int) -> float | None:
    try:
        from inaf_batch.evaluation.peers import kiss_icp_poses
    except ImportError:
        return None
    from inaf_batch.sources.kitti import read_bin

    started = time.perf_counter()  # reading the .bin files included, as our ingest is
    kiss_icp_poses(read_bin(path) for path in sorted((root / "sequences" / "00" / "velodyne").glob("*.bin")))
    return frames / (time.perf_counter() - started)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--trajectory", default="kitti:10")
    parser.add_argument("--seed", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "drive"
        simulate(args.trajectory, root, frames=f"0:{args.frames}", fmt="kitti", seed=args.seed, sequence="00")
        print(f"{args.trajectory}, {args.frames} frames, seed {args.seed}; cold runs, ms per frame by stage:")
        odometry_only = with_loop_closure(load_pipeline("inaf"), False)
        runs = [*[(load_pipeline(p), {}) for p in PIPELINES], (odometry_only, {}), (odometry_only, {"fusion.adapt": False})]
        for pipeline, overrides in runs:
            cache = Path(tmp) / f"cache-{pipeline.name}-{len(overrides)}"
            result = inaf_batch.run(root, sequence="00", pipeline=pipeline, out=Path(tmp) / "out", cache_dir=cache, overrides=overrides)
            seconds = stage_seconds(result, cache)
            total = sum(seconds.values())
            parts = ", ".join(f"{name} {1000 * s / args.frames:.1f}" for name, s in seconds.items() if s > 0.0005 * args.frames)
            label = pipeline.name + (" (adapt off)" if overrides else "")
            print(f"  {label:<18} {args.frames / total:6.2f} frames/s   t_err {result.metrics['t_err_pct']}   [{parts}]")
        fps = kiss_fps(root, args.frames)
        if fps is not None:
            print(f"  {'KISS-ICP 1.3.0':<18} {fps:6.2f} frames/s")


if __name__ == "__main__":
    main()
