"""Inference cost per frame of the learned pipelines on one torch thread (--threads): range image,
CNN, fusion and LSTM, measured on the real KITTI scans (goal: at most 40 ms a frame for all of it).

    .venv/bin/python benchmarks/bench_inference.py [--checkpoint PATH] [--repeat 30]

Times one frame at a time, as a stream would; the stages batch the CNN (`dl_pe.batch_size`),
which is cheaper per frame than this.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from inaf_batch.geometry.range_image import project, stack_pair
from inaf_batch.nn.bundle import load_learned
from inaf_batch.sources.kitti import read_bin
from inaf_batch.weights import resolve

REAL = Path(__file__).resolve().parent.parent / "tests/data/kitti_real_00_f01-10/sequences/00/velodyne"


def per_frame_ms(fn, repeat: int) -> float:
    fn()  # warm up
    times = []
    for _ in range(repeat):
        started = time.perf_counter()
        fn()
        times.append(time.perf_counter() - started)
    return 1000 * float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, help="a checkpoint with the image branch [default: the shipped direct.pt]")
    parser.add_argument("--repeat", type=int, default=30)
    parser.add_argument("--threads", type=int, default=1, help="torch threads [default: 1, as the pipeline's stages run it]")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model = load_learned(args.checkpoint or resolve("direct"))
    scans = [read_bin(p) for p in sorted(REAL.glob("*.bin"))]
    config = model.range_image
    images = [project(s, config).astype(np.float16) for s in scans]
    pair = torch.from_numpy(stack_pair(images[0], images[1])).float().unsqueeze(0)
    icp = torch.zeros(1, 1, model.config.icp_in_dim)
    base = torch.eye(4, dtype=torch.float64).view(1, 1, 4, 4)
    with torch.inference_mode():
        theta = model.encoder(pair).view(1, 1, -1)
        state = model.net(icp, theta, base).state
        parts = {
            "range image (projection + normals)": per_frame_ms(lambda: project(scans[3], config), args.repeat),
            "CNN on the image pair": per_frame_ms(lambda: model.encoder(pair), args.repeat),
            "encoders + fusion + LSTM step": per_frame_ms(lambda: model.net(icp, theta, base, state), args.repeat),
        }
    total = sum(parts.values())
    print(f"{model.meta.get('pipeline', 'learned')} model, images {config.height} x {config.width}, {torch.get_num_threads()} threads, median of {args.repeat}:")
    for name, ms in parts.items():
        print(f"  {name:<38} {ms:6.2f} ms")
    print(f"  {'total learned part per frame':<38} {total:6.2f} ms (goal <= 40 ms)")


if __name__ == "__main__":
    main()
