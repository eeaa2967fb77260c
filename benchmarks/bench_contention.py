"""What running beside ICP costs ICP: its ms a frame alone, beside a thread running the DL-PE
encoder (the shipped inaf checkpoint on one torch thread, as dl_pe runs beside icp_qe), beside a
thread thinning scans (map_scans' numpy work: voxel keys sorted a scan at a time), and beside a
process doing the same thinning. Each neighbour's own ms an item, alone and beside ICP, is shown
too. The four cases run in turn, --repeat times; the medians are compared.

    .venv/bin/python benchmarks/bench_contention.py [--input KITTI_ROOT --sequence NN --frames A:B] [--passes 8] [--repeat 3]

Without --input, the ten real KITTI 00 scans in tests/data, registered --passes times over (a
fresh odometry each pass). Why it matters: ICP is the run's critical path, and the run's stages are
threads of one process, so a stage beside ICP shares the interpreter lock with it as well as the
cores. The process case tells the two apart: what a thread costs ICP beyond it is the lock's part.
"""

from __future__ import annotations

import argparse
import multiprocessing
import statistics
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Self

import numpy as np
from bench_inference import REAL  # the benchmarks folder is the script's own

DL_PE, THINNING = "DL-PE encoder, ms a batch of 4 pairs", "thinning, ms a scan"


@dataclass(frozen=True)
class Scans:
    bins: tuple[Path, ...]

    def load(self) -> list[np.ndarray]:
        from inaf_batch.sources.kitti import read_bin

        return [read_bin(path) for path in self.bins]


def icp_ms_a_frame(scans: list[np.ndarray], passes: int) -> float:
    """ICP (icp_qe's odometry, default settings) over ``scans``, ``passes`` times from a fresh map."""
    from inaf_batch.registration.deskew import DeskewingOdometry
    from inaf_batch.registration.icp import IcpConfig

    started = time.perf_counter()
    for _ in range(passes):
        odometry = DeskewingOdometry(IcpConfig())
        for index, scan in enumerate(scans):
            odometry.register_frame(np.ascontiguousarray(scan[:, :3], dtype=np.float64), None, 0.1 * index)
    return 1000 * (time.perf_counter() - started) / (passes * len(scans))


class Neighbour:
    """A workload run in a loop on its own thread until stopped; counts the items it did."""

    def __init__(self, step: Callable[[int], None]) -> None:
        self.step, self.items, self.seconds = step, 0, 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def _loop(self) -> None:
        started = time.perf_counter()
        while not self._stop.is_set():
            self.step(self.items)
            self.items += 1
        self.seconds = time.perf_counter() - started

    def __enter__(self) -> Self:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    @property
    def ms_an_item(self) -> float:
        return 1000 * self.seconds / max(1, self.items)


def dl_pe_step(scans: list[np.ndarray]) -> Callable[[int], None]:
    """One dl_pe batch (4 pairs, each image described once) on one torch thread, images made beforehand."""
    import torch

    from inaf_batch.geometry.range_image import project
    from inaf_batch.nn.threads import one_torch_thread
    from inaf_batch.stages.dl_pe import DlPeConfig, load_model

    model = load_model("inaf")
    pairs = DlPeConfig().batch_size
    images = torch.stack([torch.from_numpy(project(s, model.range_image).astype(np.float16)).float() for s in scans])
    starts = list(range(0, len(images) - pairs, pairs)) or [0]

    def step(item: int) -> None:
        start = starts[item % len(starts)]
        with torch.inference_mode(), one_torch_thread():
            model.encoder.sequence(images[start : start + pairs + 1])

    return step


def thinning_step(scans: list[np.ndarray]) -> Callable[[int], None]:
    from inaf_batch.stages.map_scans import MapScansConfig, thinned_indices

    config = MapScansConfig()
    return lambda item: thinned_indices(scans[item % len(scans)], config)


def _thinning_process(scans: Scans, ready: Any, stop: Any) -> None:
    """The thinning loop in a process of its own; ``ready`` once it runs, until ``stop`` (events)."""
    step = thinning_step(scans.load())
    step(0)
    ready.set()
    item = 0
    while not stop.is_set():
        step(item)
        item += 1


def alone_ms(step: Callable[[int], None], items: int) -> float:
    step(0)  # warm up
    started = time.perf_counter()
    for item in range(items):
        step(item)
    return 1000 * (time.perf_counter() - started) / items


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--input", type=Path, help="a KITTI odometry root [default: the real scans in tests/data]")
    parser.add_argument("--sequence", default="00")
    parser.add_argument("--frames", help="A:B of the sequence [default: all]")
    parser.add_argument("--passes", type=int, default=8, help="times ICP registers the scans over, each from a fresh map")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    if args.input is None:
        bins = tuple(sorted(REAL.glob("*.bin")))
    else:
        from inaf_batch.sources.base import FrameSelection
        from inaf_batch.sources.kitti import KittiSource

        bins = tuple(KittiSource(args.input, args.sequence, FrameSelection.parse(args.frames)).bins)
    scans = Scans(bins).load()
    dl_pe, thinning = dl_pe_step(scans), thinning_step(scans)
    neighbours_alone = {DL_PE: alone_ms(dl_pe, 20), THINNING: alone_ms(thinning, 50)}
    icp_ms_a_frame(scans[:3], 1)  # warm up (imports, first trees)
    context = multiprocessing.get_context("spawn")
    cases: dict[str, list[float]] = {k: [] for k in ("alone", "beside a DL-PE thread", "beside a thinning thread", "beside a thinning process")}
    beside: dict[str, list[float]] = {DL_PE: [], THINNING: []}
    for rep in range(args.repeat):
        cases["alone"].append(icp_ms_a_frame(scans, args.passes))
        with Neighbour(dl_pe) as neighbour:
            cases["beside a DL-PE thread"].append(icp_ms_a_frame(scans, args.passes))
        beside[DL_PE].append(neighbour.ms_an_item)
        with Neighbour(thinning) as neighbour:
            cases["beside a thinning thread"].append(icp_ms_a_frame(scans, args.passes))
        beside[THINNING].append(neighbour.ms_an_item)
        ready, stop = context.Event(), context.Event()
        process = context.Process(target=_thinning_process, args=(Scans(bins), ready, stop), daemon=True)
        process.start()
        ready.wait()
        cases["beside a thinning process"].append(icp_ms_a_frame(scans, args.passes))
        stop.set()
        process.join()
        print(f"repeat {rep + 1}: " + ", ".join(f"{name} {values[-1]:.1f}" for name, values in cases.items()) + " ms a frame", flush=True)
    base = statistics.median(cases["alone"])
    print(f"\nICP on {len(scans)} scans x {args.passes} passes, median of {args.repeat} (ms a frame):\n")
    print("| ICP | ms a frame | against alone |\n| --- | --- | --- |")
    for name, values in cases.items():
        print(f"| {name} | {statistics.median(values):.1f} | {statistics.median(values) / base:.2f}x |")
    print("\n| neighbour | alone | beside ICP (thread) |\n| --- | --- | --- |")
    for name, value in neighbours_alone.items():
        print(f"| {name} | {value:.1f} | {statistics.median(beside[name]):.1f} |")


if __name__ == "__main__":
    main()
