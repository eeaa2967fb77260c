"""The DAG end to end through the library on real KITTI scans: caching, invalidation, re-runs of
single stages, failures that leave no entry, and damaged entries recomputed."""

from __future__ import annotations

import json

import numpy as np
import pytest

import inaf_batch
from inaf_batch.errors import InputError

FRAMES = 4


def _run(root, tmp_path, **kwargs):
    return inaf_batch.run(root, sequence="00", pipeline="icp", out=tmp_path / "out", cache_dir=tmp_path / "cache", **kwargs)


def _state(result):
    return {r.name: r.cached for r in result.records}


def test_second_run_is_all_cached_and_identical(kitti_copy, tmp_path):
    root = kitti_copy(FRAMES)
    first = _run(root, tmp_path)
    assert _state(first) == {"ingest": False, "icp_qe": False, "odometry": False, "metrics": False}
    trajectory = (tmp_path / "out" / "trajectory_kitti.txt").read_bytes()
    second = _run(root, tmp_path)
    assert _state(second) == dict.fromkeys(_state(first), True)
    assert (tmp_path / "out" / "trajectory_kitti.txt").read_bytes() == trajectory
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert [s["cached"] for s in manifest["stages"]] == [True] * 4
    assert {"name", "key", "cached", "seconds", "rows"} <= set(manifest["stages"][0])
    assert manifest["versions"]["numpy"] == np.__version__
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["frames"] == FRAMES and metrics["ate_rmse_m"] >= 0
    assert metrics["t_err_pct"] is None and "100 m" in metrics["note"]


def test_force_and_set_recompute_exactly_what_changed(kitti_copy, tmp_path):
    root = kitti_copy(FRAMES)
    _run(root, tmp_path)
    forced = _run(root, tmp_path, force=["metrics"])
    assert _state(forced) == {"ingest": True, "icp_qe": True, "odometry": True, "metrics": False}
    changed = _run(root, tmp_path, overrides=["icp_qe.max_iterations=7"])
    assert _state(changed) == {"ingest": True, "icp_qe": False, "odometry": False, "metrics": False}
    again = _run(root, tmp_path, overrides={"icp_qe.max_iterations": 7})
    assert all(_state(again).values())


def test_only_until_and_from(kitti_copy, tmp_path):
    root = kitti_copy(FRAMES)
    with pytest.raises(InputError, match="not cached"):
        _run(root, tmp_path, only="odometry")
    until = _run(root, tmp_path, until="icp_qe")
    assert _state(until) == {"ingest": False, "icp_qe": False}
    only = _run(root, tmp_path, only="odometry")
    assert _state(only) == {"ingest": True, "icp_qe": True, "odometry": False, "metrics": False}
    later = _run(root, tmp_path, from_stage="odometry")
    assert _state(later) == {"ingest": True, "icp_qe": True, "odometry": False, "metrics": False}


def test_frames_selection_and_sensor_frame_trajectory(kitti_copy, tmp_path):
    root = kitti_copy(6)
    result = _run(root, tmp_path, frames="1:5")
    assert result.records[0].rows == 4
    poses = np.loadtxt(tmp_path / "out" / "trajectory_kitti.txt")
    gt = np.loadtxt(root / "poses" / "00.txt")[1:5]
    assert poses.shape == (4, 12)
    assert np.allclose(poses[0], gt[0])  # the estimate starts at the ground truth's first pose


def test_a_failing_stage_leaves_no_entry_and_keeps_the_rest(kitti_copy, tmp_path):
    root = kitti_copy(FRAMES)
    _run(root, tmp_path, until="ingest")
    cached_before = sorted(p.name for p in (tmp_path / "cache" / "ingest").iterdir())
    scan = root / "sequences/00/velodyne/000002.bin"
    scan.write_bytes(scan.read_bytes()[:-4])
    with pytest.raises(InputError, match=r"000002\.bin: size"):
        _run(root, tmp_path)
    after = sorted(p.name for p in (tmp_path / "cache" / "ingest").iterdir())
    assert set(cached_before) <= set(after)
    assert not [name for name in after if name.startswith(".tmp-")]
    # icp_qe was reading ingest's row groups as they came: it leaves nothing either
    assert not [p for p in (tmp_path / "cache" / "icp_qe").iterdir() if p.is_dir()]


def test_streamed_and_sequential_runs_write_the_same_bytes(kitti_copy, tmp_path):
    """ingest hands its row groups to icp_qe while writing them; the entries must not depend on it."""
    root = kitti_copy(FRAMES)
    streamed = inaf_batch.run(root, sequence="00", pipeline="icp", out=tmp_path / "a", cache_dir=tmp_path / "ca", overrides=["ingest.row_group_scans=1"])
    inaf_batch.run(root, sequence="00", pipeline="icp", out=tmp_path / "b", cache_dir=tmp_path / "cb", until="ingest", overrides=["ingest.row_group_scans=1"])
    sequential = inaf_batch.run(root, sequence="00", pipeline="icp", out=tmp_path / "b", cache_dir=tmp_path / "cb", overrides=["ingest.row_group_scans=1"])
    assert [r.cached for r in sequential.records] == [True, False, False, False]
    for a, b in zip(streamed.records, sequential.records):
        assert a.key == b.key
        assert (tmp_path / "ca" / a.name / a.key / "table.parquet").read_bytes() == (tmp_path / "cb" / b.name / b.key / "table.parquet").read_bytes()


def test_a_streamed_pair_reports_its_own_compute_and_its_wait_apart(kitti_copy, tmp_path):
    """icp_qe reading ingest's row groups as they are written waits for at least the first one;
    that wait is reported beside its compute time, not inside it, and each adds up to its wall."""
    root = kitti_copy(FRAMES)
    result = _run(root, tmp_path, overrides=["ingest.row_group_scans=1"])
    stages = {s["name"]: s for s in json.loads((tmp_path / "out" / "manifest.json").read_text())["stages"]}
    ingest, icp = stages["ingest"], stages["icp_qe"]
    assert icp["wait_seconds"] > 0 and ingest["wait_seconds"] >= 0
    for stage in (ingest, icp):
        assert stage["compute_seconds"] + stage["wait_seconds"] <= stage["seconds"] + 1e-3
        assert stage["compute_seconds"] > 0
    assert stages["odometry"]["wait_seconds"] == 0  # not streamed
    peaks = [stages[name]["peak_rss_mib"] for name in ("ingest", "icp_qe", "odometry", "metrics")]
    assert peaks[0] > 50 and peaks == sorted(peaks)  # the high-water mark as each stage ended
    cached = {r.name: r for r in _run(root, tmp_path, overrides=["ingest.row_group_scans=1"]).records}
    assert cached["icp_qe"].cached and cached["icp_qe"].wait_seconds == icp["wait_seconds"]  # as it was computed
    assert {r.name for r in result.records} == set(stages)


def test_non_finite_points_are_dropped_and_counted(kitti_copy, tmp_path):
    root = kitti_copy(3)
    scan = root / "sequences/00/velodyne/000001.bin"
    points = np.fromfile(scan, dtype=np.float32).reshape(-1, 4)
    points[:7, 0] = np.nan
    points[7:9, 2] = np.inf
    points.tofile(scan)
    result = _run(root, tmp_path)
    assert result.manifest["dropped_nonfinite"] == 9


def test_a_damaged_entry_is_recomputed(kitti_copy, tmp_path):
    root = kitti_copy(FRAMES)
    first = _run(root, tmp_path)
    key = first.records[1].key
    table = tmp_path / "cache" / "icp_qe" / key / "table.parquet"
    data = bytearray(table.read_bytes())
    data[100] ^= 0x55
    table.write_bytes(bytes(data))
    second = _run(root, tmp_path)
    assert _state(second) == {"ingest": True, "icp_qe": False, "odometry": True, "metrics": True}


def test_two_runs_on_one_cache_at_once(kitti_copy, tmp_path):
    """Both finish, one computes each key while the other waits on its lock, and the outputs agree."""
    import subprocess
    import sys

    root = kitti_copy(FRAMES)
    command = [sys.executable, "-m", "inaf_batch.cli", "run", "--pipeline", "icp", "--input", str(root), "--sequence", "00", "--cache-dir", str(tmp_path / "cache")]
    runs = [subprocess.Popen([*command, "--out", str(tmp_path / f"out{i}")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    for proc in runs:
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
    assert (tmp_path / "out0/trajectory_kitti.txt").read_bytes() == (tmp_path / "out1/trajectory_kitti.txt").read_bytes()
    for stage in ["ingest", "icp_qe", "odometry", "metrics"]:
        assert len(list((tmp_path / "cache" / stage).glob("*/manifest.json"))) == 1
        assert not list((tmp_path / "cache" / stage).glob(".tmp-*"))
    computed = [json.loads((tmp_path / f"out{i}/manifest.json").read_text())["stages"] for i in range(2)]
    for a, b in zip(*computed):
        assert a["key"] == b["key"]
        assert a["cached"] != b["cached"], a["name"]  # exactly one run computed each stage


INAF_STAGES = ("ingest", "icp_qe", "alignment", "range_image", "dl_pe", "fusion", "odometry", "loops", "backend", "map_scans", "map", "metrics")


def _tables(cache, result):
    return {r.name: (cache / r.name / r.key / "table.parquet").read_bytes() for r in result.records}


@pytest.mark.slow
def test_stages_side_by_side_write_the_bytes_of_one_stage_at_a_time(kitti_copy, tmp_path):
    """inaf computes ingest, icp_qe, range_image and dl_pe as one task (the last three reading
    their upstream's row groups as they come), then loops beside map_scans; a run that computes
    one stage per call, each from the cached ones before it, must write the same bytes."""
    root = kitti_copy(FRAMES)
    options = {"sequence": "00", "pipeline": "inaf", "overrides": ["ingest.row_group_scans=1"]}
    together = inaf_batch.run(root, out=tmp_path / "a", cache_dir=tmp_path / "ca", **options)
    assert [r.name for r in together.records] == list(INAF_STAGES) and not any(r.cached for r in together.records)
    streamed = {r.name: r.wait_seconds for r in together.records}
    assert streamed["icp_qe"] > 0 and streamed["range_image"] > 0 and streamed["dl_pe"] > 0
    for name in INAF_STAGES:
        alone = inaf_batch.run(root, out=tmp_path / "b", cache_dir=tmp_path / "cb", until=name, lanes=1, **options)
        assert [r.cached for r in alone.records] == [True] * (len(alone.records) - 1) + [False]
    assert _tables(tmp_path / "ca", together) == _tables(tmp_path / "cb", alone)
    assert (tmp_path / "a" / "trajectory_kitti.txt").read_bytes() == (tmp_path / "b" / "trajectory_kitti.txt").read_bytes()
    one_lane = inaf_batch.run(root, out=tmp_path / "c", cache_dir=tmp_path / "cc", lanes=1, **options)
    waits = {r.name: r.wait_seconds for r in one_lane.records}
    assert waits["icp_qe"] > 0 and waits["dl_pe"] > 0  # pairs: ingest to icp_qe, then range_image to dl_pe
    assert _tables(tmp_path / "cc", one_lane) == _tables(tmp_path / "ca", together)


def test_a_failed_reader_lets_the_stages_beside_it_commit(kitti_copy, tmp_path, monkeypatch):
    """dl_pe fails while it reads range_image as it is written: range_image, ingest and icp_qe,
    computed in the same task, still commit; no stage after them starts, nothing half written stays."""
    import dataclasses

    def broken(ctx):
        next(iter(ctx.inputs["range_image"].iter_batches()))
        raise InputError("dl_pe", "broken on purpose")

    from inaf_batch.stages import STAGES

    monkeypatch.setitem(STAGES, "dl_pe", dataclasses.replace(STAGES["dl_pe"], compute=broken))
    root = kitti_copy(FRAMES)
    with pytest.raises(InputError, match="broken on purpose"):
        inaf_batch.run(root, sequence="00", pipeline="inaf", out=tmp_path / "out", cache_dir=tmp_path / "cache", overrides=["ingest.row_group_scans=1"])
    cache = tmp_path / "cache"
    committed = {p.parent.parent.name for p in cache.glob("*/*/manifest.json")}
    assert committed == {"ingest", "icp_qe", "range_image"}
    assert not [p for p in cache.glob("*/.tmp-*")]


def test_only_refuses_before_computing_anything_when_an_earlier_stage_is_not_cached(kitti_copy, tmp_path):
    """inaf --only range_image after a run --until icp_qe: alignment, before range_image, is missing;
    range_image (whose own input is cached) must not be computed first."""
    root = kitti_copy(FRAMES)
    options = {"sequence": "00", "pipeline": "inaf", "out": tmp_path / "out", "cache_dir": tmp_path / "cache"}
    inaf_batch.run(root, until="icp_qe", **options)
    with pytest.raises(InputError, match="'alignment': is not cached, so --only range_image cannot run"):
        inaf_batch.run(root, only="range_image", **options)
    assert not (tmp_path / "cache" / "range_image").exists() or not list((tmp_path / "cache" / "range_image").glob("*/manifest.json"))


def test_a_stage_listed_twice_is_refused(kitti_copy, tmp_path):
    from inaf_batch.errors import ConfigError

    pipeline = tmp_path / "twice.toml"
    pipeline.write_text('[pipeline]\nname = "twice"\nstages = ["ingest", "icp_qe", "icp_qe", "odometry", "metrics"]\n')
    with pytest.raises(ConfigError, match="stage 'icp_qe' is listed twice"):
        inaf_batch.run(kitti_copy(FRAMES), sequence="00", pipeline=str(pipeline), out=tmp_path / "out", cache_dir=tmp_path / "cache")
