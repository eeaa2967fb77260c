"""Every speed, memory and accuracy bar in one command, written to benchmarks/results.md.

    .venv/bin/python benchmarks/run_all.py [--frames 500] [--long 4541] [--work out/bench] [--repeat 3]

1. Accuracy and throughput: the `icp` and `inaf` pipelines and KISS-ICP on the same scans - the
   real KITTI 00 frames in tests/data and simulated KITTI 09 and 10 (seed 2, frames 0:--frames),
   each drive's three methods --repeat times in turn, the run of median time shown: a shared
   machine's speed drifts (on the 2-core machine of results.md, by up to 1.7x within minutes), and
   taking turns lets a slow spell hit every method alike.
2. Memory against sequence length: `inaf` (the default pipeline, loop closure and map included) on
   500, 1,500 and --long frames of a simulated KITTI 00 (seed 7), KISS-ICP beside it on the
   shorter two.
3. Backend-only re-run (`--only backend --set backend.loop_threshold=0.25`) against the cold run
   of the longest drive.

Every measured run is its own process with its own empty cache, timed from start to exit (startup,
reading, caching and writing the outputs included) and its peak resident memory taken from the
kernel (wait4's ru_maxrss). KISS-ICP is timed the same way, from reading the first .bin to writing
its poses. The simulated drives are kept in --work and reused when they are complete.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
REAL = REPO / "tests/data/kitti_real_00_f01-10"
CLI = [str(Path(sys.executable).parent / "inaf-batch")]  # the command a user runs


@dataclass(frozen=True)
class Measured:
    command: list[str]
    seconds: float
    peak_rss_mb: float
    frames: int
    metrics: dict
    stages: tuple[dict, ...] = ()  # the run's manifest.json: each stage's compute and wait seconds and peak RSS

    @property
    def fps(self) -> float:
        return self.frames / self.seconds


def median_run(runs: list[Measured]) -> Measured:
    """The run of median wall time (of an even count, the faster of the middle two)."""
    return sorted(runs, key=lambda m: m.seconds)[(len(runs) - 1) // 2]


def measure(command: list[str]) -> tuple[float, float]:
    """(wall seconds, peak RSS in MiB) of one process run to its end; a failure stops the benchmark."""
    started = time.perf_counter()
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=REPO)
    _, status, usage = os.wait4(process.pid, 0)
    seconds = time.perf_counter() - started
    stderr = process.stderr.read().decode(errors="replace") if process.stderr else ""
    process.returncode = os.waitstatus_to_exitcode(status)
    if process.returncode != 0:
        sys.exit(f"run_all: {shlex.join(command)} failed ({process.returncode}): {stderr.strip()[-500:]}")
    return seconds, usage.ru_maxrss / 1024.0  # Linux reports KiB


def run_pipeline(root: Path, sequence: str, pipeline: str, work: Path, frames: int, frame_range: str | None = None,
                 keep_cache: bool = False) -> Measured:
    """One cold run in its own process; its cache is removed afterwards unless ``keep_cache`` (the
    longest run's serves the backend-only re-run): the 4,541-frame run's alone takes 7.5 GB."""
    name = f"{pipeline}-{sequence}-{frames}"
    out, cache = work / "runs" / name, work / "caches" / name
    shutil.rmtree(out, ignore_errors=True)
    shutil.rmtree(cache, ignore_errors=True)
    command = [*CLI, "run", "--input", str(root), "--sequence", sequence, "--pipeline", pipeline, "--out", str(out), "--cache-dir", str(cache)]
    if frame_range:
        command += ["--frames", frame_range]
    seconds, rss = measure(command)
    if not keep_cache:
        shutil.rmtree(cache, ignore_errors=True)
    stages = tuple(json.loads((out / "manifest.json").read_text())["stages"])
    return Measured(command, seconds, rss, frames, json.loads((out / "metrics.json").read_text()), stages)


def run_kiss(root: Path, sequence: str, work: Path, frames: int, frame_range: str | None = None) -> Measured:
    out = work / "runs" / f"kiss-{sequence}-{frames}.json"
    command = [sys.executable, str(Path(__file__).resolve()), "kiss", "--input", str(root), "--sequence", sequence, "--result", str(out)]
    if frame_range:
        command += ["--frames", frame_range]
    seconds, rss = measure(command)
    return Measured(command, seconds, rss, frames, json.loads(out.read_text()))


def kiss_main(argv: list[str]) -> None:
    """The KISS-ICP run as its own process: read the .bin files, register, score against the truth."""
    parser = argparse.ArgumentParser(prog="run_all.py kiss")
    parser.add_argument("--input", type=Path, required=True)
    parser.add_argument("--sequence", required=True)
    parser.add_argument("--frames")
    parser.add_argument("--result", type=Path, required=True)
    args = parser.parse_args(argv)
    from inaf_batch.evaluation.peers import kiss_icp_poses
    from inaf_batch.evaluation.report import compute_metrics
    from inaf_batch.geometry.frames import sensor_to_reference
    from inaf_batch.sources.base import FrameSelection
    from inaf_batch.sources.kitti import KittiSource, read_bin

    source = KittiSource(args.input, args.sequence, FrameSelection.parse(args.frames))
    poses = kiss_icp_poses(read_bin(path) for path in source.bins)
    gt = source.gt_poses
    metrics = {"frames": len(poses)}
    if gt is not None:
        metrics = compute_metrics(gt, sensor_to_reference(poses, source.sensor_to_gt, gt[0]), fps=None)
    args.result.parent.mkdir(parents=True, exist_ok=True)
    args.result.write_text(json.dumps(metrics, sort_keys=True))


def simulated(work: Path, trajectory: str, frames: int, seed: int) -> tuple[Path, str]:
    """A simulated KITTI root with that drive, made once and reused while complete."""
    sequence = trajectory.split(":")[1]
    root = work / f"sim-{sequence}-{frames}-seed{seed}"
    velodyne = root / "sequences" / sequence / "velodyne"
    if not (velodyne.is_dir() and len(list(velodyne.glob("*.bin"))) == frames):
        print(f"simulating {trajectory} frames 0:{frames} (seed {seed}) into {root}", flush=True)
        subprocess.run([*CLI, "simulate", "--trajectory", trajectory, "--frames", f"0:{frames}", "--seed", str(seed),
                        "--out", str(root), "--overwrite"], check=True, cwd=REPO, stdout=subprocess.DEVNULL)
    return root, sequence


def machine() -> str:
    model = "unknown CPU"
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        model = next((line.split(":", 1)[1].strip() for line in cpuinfo.read_text().splitlines() if line.startswith("model name")), model)
    memory = ""
    meminfo = Path("/proc/meminfo")
    if meminfo.exists():
        kib = int(meminfo.read_text().split()[1])
        memory = f", {kib / 2**20:.0f} GiB RAM"
    import numpy
    import torch

    return (f"{model}, {len(os.sched_getaffinity(0))} cores available{memory}; {platform.system()} {platform.release()}, "
            f"Python {platform.python_version()}, numpy {numpy.__version__}, torch {torch.__version__}")


def _shown(argument: str) -> str:
    """A command's argument as a reader would type it: paths relative to the repository."""
    if argument == sys.executable:
        return ".venv/bin/python"
    if argument == CLI[0]:
        return ".venv/bin/inaf-batch"
    return os.path.relpath(argument, REPO) if argument.startswith(str(REPO)) else argument


def _f(value, digits: int = 3) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def stage_table(runs: list[tuple[str, Measured]]) -> list[str]:
    """Where the time goes: each stage's own compute ms a frame per run (what it waited on a streamed
    partner in brackets), and its peak RSS in the last run."""
    if not runs:
        return []
    names = [stage["name"] for stage in runs[-1][1].stages]
    lines = ["## Where the time goes", "",
             "Each stage's own compute, in ms a frame (in brackets: the time it waited for a streamed partner, not counted), "
             "from the runs' `manifest.json`; peak RSS is the process's peak when the stage ended. Stages run side by side "
             "(ingest, icp_qe, range_image and dl_pe at once; loops beside map_scans), sharing the two cores: their compute "
             "times overlap, and \"all stages\" sums them, more than the stages' wall time.", "",
             "| stage | " + " | ".join(f"{label}, ms a frame" for label, _ in runs) + f" | {runs[-1][0]}, peak RSS MiB |",
             "| --- | " + " | ".join("---:" for _ in runs) + " | ---: |"]
    for name in names:
        cells = []
        for _, m in runs:
            stage = next((s for s in m.stages if s["name"] == name), None)
            if stage is None:
                cells.append("")
                continue
            wait = stage.get("wait_seconds") or 0.0
            cells.append(f"{1000 * stage['compute_seconds'] / m.frames:.1f}" + (f" ({1000 * wait / m.frames:.1f})" if wait else ""))
        last = next(s for s in runs[-1][1].stages if s["name"] == name)
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {_f(last.get('peak_rss_mib'), 0)} |")
    totals = [f"{1000 * sum(s['compute_seconds'] for s in m.stages) / m.frames:.1f}" for _, m in runs]
    lines += [f"| all stages | " + " | ".join(totals) + " | |", ""]
    return lines


def write_results(path: Path, args: argparse.Namespace, accuracy: list[tuple[str, str, Measured]],
                  memory: list[tuple[str, Measured]], rerun: tuple[Measured, float], started: float,
                  tries: dict[tuple[str, str], list[Measured]]) -> None:
    lines = ["# Benchmark results", "",
             f"Written by `{shlex.join(['benchmarks/run_all.py', *sys.argv[1:]])}` on {time.strftime('%Y-%m-%d')} "
             f"in {(time.perf_counter() - started) / 60:.0f} minutes.", "",
             f"Machine: {machine()}.", "",
             f"Every figure is one process run from start to exit with its own empty cache (in the first table, the run of "
             f"median time of {max(1, args.repeat)} taking turns with the other methods on the drive): frames/s is frames over the "
             "wall time (startup, reading, caching and writing the outputs included), peak memory the kernel's peak "
             "resident set of that process. KISS-ICP 1.3.0 runs with its KITTI settings (1 m voxels, 100 m range) from "
             "reading the .bin files to its poses. Accuracy: KITTI's t_err (%) and r_err (deg/100 m) over all segments, "
             "ATE RMSE in m. `inaf` is the default pipeline: both branches, INAF, the LSTM head, loop closure and the map.", "",
             "## Throughput and accuracy", "",
             "| drive | method | frames | frames/s | ratio to KISS-ICP | frames/s, stages only | peak RSS MiB | t_err % | r_err deg/100m | ATE m |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    kiss_fps = {drive: m.fps for drive, method, m in accuracy if method == "KISS-ICP"}
    for drive, method, m in accuracy:
        lines.append(f"| {drive} | {method} | {m.frames} | {m.fps:.2f} | {m.fps / kiss_fps[drive]:.2f} | {_f(m.metrics.get('wall_fps'), 2)} | {m.peak_rss_mb:.0f} | "
                     f"{_f(m.metrics.get('t_err_pct'))} | {_f(m.metrics.get('r_err_deg_per_100m'))} | {_f(m.metrics.get('ate_rmse_m'))} |")
    lines += ["", "Each run's frames/s, in the order they ran: " + "; ".join(
        f"{drive.split(',')[0]} {method} " + ", ".join(f"{m.fps:.2f}" for m in runs) for (drive, method), runs in tries.items()) + "."]
    lines += ["", "The real KITTI frames are ten: too short for a KITTI segment (t_err needs 100 m), so only ATE is defined, and "
              "too few for a rate: the process's start (imports, planning, plots) outweighs them. \"Stages only\" is the run's "
              "own clock (frames over the stages' wall time, without the process's start and the export: metrics.json's `wall_fps`).", "",
              *stage_table([(f"{drive}, {method}", m) for drive, method, m in accuracy if method == "inaf"]
                           + [(f"{m.frames} frames, inaf", m) for method, m in memory if method == "inaf" and m.frames == max(x.frames for _, x in memory)]),
              "## Memory against sequence length", "",
              "| run | frames | peak RSS MiB | MiB per 1,000 frames over the 500-frame run | frames/s | loops accepted |",
              "| --- | ---: | ---: | ---: | ---: | ---: |"]
    base = {method: m for method, m in memory if m.frames == min(x.frames for _, x in memory)}
    for method, m in memory:
        growth = "" if m is base[method] else f"{(m.peak_rss_mb - base[method].peak_rss_mb) / (m.frames - base[method].frames) * 1000:.0f}"
        lines.append(f"| {method} | {m.frames} | {m.peak_rss_mb:.0f} | {growth} | {m.fps:.2f} | {m.metrics.get('loops_accepted', '')} |")
    cold, ratio = rerun
    inaf_long = max((m for method, m in memory if method == "inaf"), key=lambda m: m.frames)
    lines += ["", "## Backend-only re-run", "",
              f"`--only backend --set backend.loop_threshold=0.25` on the {inaf_long.frames}-frame drive: {cold.seconds:.1f} s against "
              f"{inaf_long.seconds:.1f} s cold, **{ratio:.1f}x** (goal 20x).", "",
              "## Bars", ""]
    geometric = [m.fps / kiss_fps[d] for d, method, m in accuracy if method == "icp"]
    inaf_fps = [m.fps for _, method, m in accuracy if method == "inaf"]
    peak = inaf_long.peak_rss_mb
    inaf_memory = sorted((m for method, m in memory if method == "inaf"), key=lambda m: m.frames)
    slope = ((inaf_memory[-1].peak_rss_mb - inaf_memory[-2].peak_rss_mb) / (inaf_memory[-1].frames - inaf_memory[-2].frames) * 1000
             if len(inaf_memory) > 1 else float("nan"))
    lines += [f"- `icp` at least 1.5x KISS-ICP's frames/s: {', '.join(f'{r:.2f}x' for r in geometric)} (real 10 frames, simulated 09, 10) - "
              f"{'met' if min(geometric[1:] or geometric) >= 1.5 else 'not met'} on the simulated drives",
              f"- `inaf` at least 10 frames/s on 2 cores: {', '.join(f'{f:.2f}' for f in inaf_fps)} - {'met' if min(inaf_fps[1:] or inaf_fps) >= 10 else 'not met'} on the simulated drives",
              f"- peak memory at or under 1 GiB on the {inaf_long.frames}-frame drive: {peak:.0f} MiB - {'met' if peak <= 1024 else 'not met'}",
              f"- memory growing by at most 20 MiB per 1,000 frames ({inaf_memory[-2].frames if len(inaf_memory) > 1 else '-'} to "
              f"{inaf_long.frames} frames): {slope:.0f} MiB - {'met' if slope <= 20 else 'not met'}",
              f"- backend-only re-run at least 20x faster than cold: {ratio:.1f}x - {'met' if ratio >= 20 else 'not met'}", "",
              "## Commands", "", "```"]
    for m in [m for _, _, m in accuracy] + [m for _, m in memory] + [cold]:
        lines.append(shlex.join(_shown(c) for c in m.command))
    lines += ["```", ""]
    path.write_text("\n".join(lines))


def main() -> None:
    if sys.argv[1:2] == ["kiss"]:
        return kiss_main(sys.argv[2:])
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=500, help="frames of simulated KITTI 09 and 10")
    parser.add_argument("--long", type=int, default=4541, help="frames of the longest memory run (KITTI 00 has 4,541)")
    parser.add_argument("--work", type=Path, default=REPO / "out/bench", help="simulated drives, runs and caches")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks/results.md")
    parser.add_argument("--repeat", type=int, default=3, help="runs of each method on each drive of part 1, in turn; the median shown")
    args = parser.parse_args()
    started = time.perf_counter()
    args.work.mkdir(parents=True, exist_ok=True)

    accuracy: list[tuple[str, str, Measured]] = []
    drives = [("real KITTI 00, frames 1-10", REAL, "00", 10)]
    for trajectory in ("kitti:09", "kitti:10"):
        root, sequence = simulated(args.work, trajectory, args.frames, seed=2)
        drives.append((f"simulated KITTI {sequence}, 0:{args.frames}", root, sequence, args.frames))
    tries: dict[tuple[str, str], list[Measured]] = {}
    for drive, root, sequence, frames in drives:
        methods = (("KISS-ICP", lambda: run_kiss(root, sequence, args.work, frames)),
                   ("icp", lambda: run_pipeline(root, sequence, "icp", args.work, frames)),
                   ("inaf", lambda: run_pipeline(root, sequence, "inaf", args.work, frames)))
        for _ in range(max(1, args.repeat)):
            for method, run in methods:
                measured = run()
                tries.setdefault((drive, method), []).append(measured)
                print(f"{drive:32} {method:9} {measured.fps:6.2f} frames/s  {measured.peak_rss_mb:6.0f} MiB", flush=True)
        accuracy += [(drive, method, median_run(tries[drive, method])) for method, _ in methods]

    root, sequence = simulated(args.work, "kitti:00", args.long, seed=7)
    memory: list[tuple[str, Measured]] = []
    for frames in [n for n in (500, 1500) if n < args.long] + [args.long]:
        frame_range = f"0:{frames}"
        runs = [("inaf", lambda: run_pipeline(root, sequence, "inaf", args.work, frames, frame_range, keep_cache=frames == args.long))]
        if frames < args.long:
            runs.append(("KISS-ICP", lambda: run_kiss(root, sequence, args.work, frames, frame_range)))
        for method, run in runs:
            measured = run()
            memory.append((method, measured))
            print(f"memory {method:9} {frames:5} frames  {measured.peak_rss_mb:6.0f} MiB  {measured.fps:6.2f} frames/s", flush=True)

    longest = max((m for method, m in memory if method == "inaf"), key=lambda m: m.frames)
    rerun_command = [*longest.command, "--only", "backend", "--set", "backend.loop_threshold=0.25"]
    seconds, rss = measure(rerun_command)
    rerun = Measured(rerun_command, seconds, rss, longest.frames, {})
    print(f"backend-only re-run {seconds:.1f} s against {longest.seconds:.1f} s cold", flush=True)
    write_results(args.out, args, accuracy, memory, (rerun, longest.seconds / seconds), started, tries)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
