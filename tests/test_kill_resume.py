"""Crash and resume on real KITTI scans, through the console script: a run SIGKILLed at several
points and run again ends with the outputs of a run never interrupted, byte for byte (the
wall-time fields aside, see ``faults.outputs``); a cache entry damaged on disk is found by its
checksums and recomputed. (Two runs on one cache at once: test_pipeline.py.)

The kill points are states of the cache and --out that the run reaches (a stage's temporary
entry of that very process, a committed entry, an export half done), watched from outside: no
hook in the product, and each point is reached whatever the machine's speed."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import pytest

import inaf_batch
from inaf_batch.engine.cache import CacheStore

from .faults import cli, command, copy_drive, environment, outputs

FRAMES = 5
State = Callable[[int, Path, Path], bool]  # (pid of the run, cache, out) -> kill now?


def _writing(stage: str) -> State:
    return lambda pid, cache, out: any((cache / stage).glob(f".tmp-*-{pid}-*"))


def _committed(stage: str) -> State:
    return lambda pid, cache, out: any((cache / stage).glob("*/manifest.json"))


def _both(a: State, b: State) -> State:
    return lambda pid, cache, out: a(pid, cache, out) and b(pid, cache, out)


def _exporting(pid: int, cache: Path, out: Path) -> bool:
    return (out / "trajectory_kitti.txt").exists() and not (out / "manifest.json").exists()


def _export_file_open(pid: int, cache: Path, out: Path) -> bool:
    return any(out.glob(f".*.tmp-{pid}*"))


# In order, each on the cache and --out the kills before it left: ingest half written; icp_qe
# half written after ingest was committed; after icp_qe (odometry, metrics or the export); the
# export half done (trajectories written, plots and manifest not yet); an output file half
# written (its temporary file stays behind in --out).
KILL_POINTS: list[tuple[str, State]] = [
    ("ingest being written", _writing("ingest")),
    ("icp_qe being written, ingest committed", _both(_committed("ingest"), _writing("icp_qe"))),
    ("icp_qe committed", _committed("icp_qe")),
    ("export half done", _exporting),
    ("an output file being written", _export_file_open),
]


def _left_a_temporary_file(out: Path) -> bool:
    return out.is_dir() and any(p.name.startswith(".") for p in out.iterdir())


def _run_args(drive: Path, out: Path, cache: Path) -> list[object]:
    return ["run", "--pipeline", "icp", "--input", drive, "--sequence", "00", "--out", out, "--cache-dir", cache]


def _kill_when(args: list[object], cache: Path, out: Path, state: State, timeout: float = 240) -> bool:
    """Start the run, SIGKILL its process group as soon as `state` holds; False if it ended first."""
    process = subprocess.Popen(command(*args), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=environment(),
                               start_new_session=True)
    deadline = time.monotonic() + timeout
    try:
        while process.poll() is None and time.monotonic() < deadline:
            if state(process.pid, cache, out):
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()
                return True
            time.sleep(0.002)
        return False
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    """A drive and the outputs and cache of one run of it never interrupted."""
    root = tmp_path_factory.mktemp("kill")
    drive = copy_drive(root / "drive", FRAMES)
    out, cache = root / "out_a", root / "cache_a"
    done = cli(*_run_args(drive, out, cache))
    assert done.returncode == 0, done.stderr
    return drive, out, cache


@pytest.mark.slow
def test_killed_runs_resume_to_identical_outputs(baseline, tmp_path):
    drive, out_a, _ = baseline
    out, cache = tmp_path / "out_b", tmp_path / "cache_b"
    for name, state in KILL_POINTS:
        # An output's temporary file lives for milliseconds: on a loaded machine the kill can land
        # just after its rename, so that point is tried again (each run exports anew) until a kill
        # leaves one behind.
        for _ in range(5 if state is _export_file_open else 1):
            assert _kill_when(_run_args(drive, out, cache), cache, out, state), f"the run ended before the kill point '{name}'"
            if _left_a_temporary_file(out):
                break
    assert _left_a_temporary_file(out), "the last kill left no temporary file in --out"
    done = cli(*_run_args(drive, out, cache))
    assert done.returncode == 0, done.stderr
    assert outputs(out) == outputs(out_a)  # no temporary file of a killed export left either
    verified = cli("cache", "verify", "--cache-dir", cache)
    assert verified.returncode == 0 and "damaged" not in verified.stdout, verified.stdout
    store = CacheStore(cache)
    assert {stage for stage, _, _ in store.entries()} == {"ingest", "icp_qe", "odometry", "metrics"}
    assert list(store.leftovers()), "the kills left no temporary entry: were they killed mid-write?"
    store.gc()  # the leftovers of the dead runs go; what a run reads stays
    assert not list(store.leftovers()) and len(list(store.entries())) == 4


def test_a_damaged_entry_is_recomputed_to_the_same_outputs(baseline, tmp_path):
    drive, out_a, cache_a = baseline
    cache = tmp_path / "cache"
    shutil.copytree(cache_a, cache)
    table = next((cache / "icp_qe").glob("*/table.parquet"))
    data = bytearray(table.read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit, same size: only the checksum can tell
    table.write_bytes(bytes(data))
    done = cli(*_run_args(drive, tmp_path / "out", cache))
    assert done.returncode == 0, done.stderr
    states = {line.split()[0]: line.split()[1] for line in done.stderr.splitlines() if line.startswith("  ")}
    assert states == {"ingest": "cached", "icp_qe": "computed", "odometry": "cached", "metrics": "cached"}
    assert outputs(tmp_path / "out") == outputs(out_a)
    assert cli("cache", "verify", "--cache-dir", cache).returncode == 0


@pytest.mark.slow
def test_ctrl_c_stops_the_stages_running_side_by_side(tmp_path):
    """SIGINT while ingest, icp_qe, range_image and dl_pe are computed at once: every stage thread
    stops, the run exits 130 with one line, leaves no temporary entry, and a second run ends
    with the outputs of a run never interrupted."""
    drive = copy_drive(tmp_path / "drive", FRAMES)
    args = ["run", "--pipeline", "inaf", "--input", drive, "--sequence", "00", "--cache-dir", tmp_path / "cache"]
    # SIGINT at its default in the run: a shell that started this suite in the background has it
    # ignored, the child inherits that, and Python then installs no KeyboardInterrupt handler
    process = subprocess.Popen(command(*args, "--out", tmp_path / "out"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                               text=True, env=environment(), preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 240
        while process.poll() is None and not _writing("dl_pe")(process.pid, tmp_path / "cache", tmp_path / "out"):
            assert time.monotonic() < deadline, "dl_pe never started"
            time.sleep(0.002)
        process.send_signal(signal.SIGINT)
        stderr = process.communicate(timeout=60)[1]
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 130 and stderr.splitlines()[-1].endswith("interrupted; finished stages stay cached"), stderr
    assert not list(CacheStore(tmp_path / "cache").leftovers())
    assert cli(*args, "--out", tmp_path / "out").returncode == 0
    # the run never interrupted, in this process: the console script is the one above
    inaf_batch.run(drive, sequence="00", pipeline="inaf", out=tmp_path / "out_b", cache_dir=tmp_path / "cache_b")
    assert outputs(tmp_path / "out") == outputs(tmp_path / "out_b")
