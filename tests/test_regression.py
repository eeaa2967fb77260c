"""`inaf-batch regress` end to end on two short simulated KITTI sequences: on a real local Ray
(2 CPUs, started once for the module) and on the local process pool, the baseline gate, a broken
sequence, bad input; and the pure baseline comparison on hand-made numbers."""

from __future__ import annotations

import json
import multiprocessing
import shutil
import subprocess
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pytest
from click.testing import CliRunner

from inaf_batch.cli import main
from inaf_batch.errors import InputError
from inaf_batch.regression.report import Verdict, aggregate, compare, judge, load_baseline
from inaf_batch.regression.runner import parse_sequences

BIN = Path(sys.executable).parent / "inaf-batch"
# Stretches of real KITTI motion that cover 100 m in few frames, so each has a KITTI segment:
# 01 on the highway (42 frames), 04 in the streets (76 frames).
SEQUENCES = {"01": (630, 672), "04": (180, 256)}
GATED = ("t_err_pct", "r_err_deg_per_100m", "ate_rmse_m")
# Every run here: half the ICP work of the default voxel (and, on these drives, no less accurate).
FAST = ("--pipeline", "icp", "--set", "icp_qe.voxel_size=1.5")  # first, so that a test's own --pipeline wins


def _simulate(root: Path, sequence: str, frames: tuple[int, int]) -> None:
    """A drive as `inaf-batch simulate --format kitti` writes it, with a quarter of the HDL-64's
    columns (500 a turn): four times faster to simulate and to register, enough for ICP."""
    from inaf_batch.io.kitti_drive import write_kitti
    from inaf_batch.sim.drive import DriveConfig, SimulatedDrive
    from inaf_batch.sim.layout import SceneConfig
    from inaf_batch.sim.sensor import Hdl64Config
    from inaf_batch.sim.trajectory import KITTI_TR
    from inaf_batch.simulate import _default_scene

    trajectory = f"kitti:{sequence}"
    config = DriveConfig(trajectory=trajectory, frames=frames, seed=1, scene=SceneConfig(kind=_default_scene(trajectory), seed=1),
                         sensor=Hdl64Config(azimuth_steps=500))
    drive = SimulatedDrive(config)
    write_kitti(map(drive.motion_compensated, drive.scans()), root, sequence, KITTI_TR, overwrite=False)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """The KITTI root and a local Ray cluster (2 CPUs), started side by side to save time."""
    import ray

    base = tmp_path_factory.mktemp("regression")
    root = base / "kitti"
    with pytest.MonkeyPatch.context() as env:
        env.setenv("RAY_USAGE_STATS_ENABLED", "0")  # no phoning home, here or from the subprocess drivers
        with ProcessPoolExecutor(len(SEQUENCES), mp_context=multiprocessing.get_context("spawn")) as pool:
            drives = [pool.submit(_simulate, root, sequence, frames) for sequence, frames in SEQUENCES.items()]
            context = ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
            for drive in drives:
                drive.result()
        yield {"base": base, "root": root, "address": context.address_info["gcs_address"]}
        ray.shutdown()


def regress(*args: object) -> subprocess.CompletedProcess:
    """The console script in its own process: a separate Ray driver, as a nightly job is."""
    command = [str(BIN)] if BIN.exists() else [sys.executable, "-m", "inaf_batch.cli"]
    return subprocess.run([*command, "regress", *FAST, *map(str, args)], capture_output=True, text=True, timeout=300)


def regress_here(*args: object):
    """The command in this process: it uses the module's Ray as it finds it connected, and that
    driver's workers stay warm from one call to the next."""
    return CliRunner().invoke(main, ["regress", *FAST, *map(str, args)])


@pytest.fixture(scope="module")
def ray_run(world):
    """A cold run on the module's Ray: every stage computed by Ray tasks."""
    out, cache = world["base"] / "ray", world["base"] / "cache-ray"
    done = regress_here("--kitti-root", world["root"], "--sequences", "01,04", "--out", out, "--cache-dir", cache, "--executor", "ray")
    assert done.exit_code == 0, done.output
    return {"out": out, "cache": cache, "document": json.loads((out / "regression.json").read_text())}


def _metrics(document: dict, sequence: str) -> dict:
    return {k: document["sequences"][sequence][k] for k in (*GATED, "rpe_trans_m", "rpe_rot_deg", "segments", "frames")}


@pytest.mark.slow
def test_ray_run_writes_the_report(world, ray_run):
    document = ray_run["document"]
    assert document["executor"]["kind"] == "ray" and document["executor"]["address"] == world["address"]
    assert {"inaf-batch", "numpy", "torch", "open3d", "gtsam", "ray"} <= set(document["versions"])
    for sequence in SEQUENCES:
        entry = document["sequences"][sequence]
        assert entry["status"] == "ok" and entry["segments"] >= 1 and entry["t_err_pct"] > 0 and entry["fps"] > 0
        assert entry["cached_stages"] == "0/4"
        for plot in (f"{sequence}_trajectory.png", f"{sequence}_segment_errors.png"):
            assert (ray_run["out"] / "plots" / plot).read_bytes()[:4] == b"\x89PNG"
        assert (ray_run["out"] / sequence / "metrics.json").is_file()
    assert document["aggregate"]["segments"] == sum(document["sequences"][s]["segments"] for s in SEQUENCES)
    assert "Gate: none" in (ray_run["out"] / "regression.md").read_text()


def test_ray_fails_against_a_baseline_with_half_the_t_err(world, ray_run):
    baseline = json.loads(json.dumps(ray_run["document"]))
    for entry in baseline["sequences"].values():
        entry["t_err_pct"] /= 2
    path = world["base"] / "half.json"
    path.write_text(json.dumps(baseline))
    out = world["base"] / "ray-half"
    done = regress_here("--kitti-root", world["root"], "--sequences", "01,04", "--out", out, "--cache-dir", ray_run["cache"],
                        "--executor", "ray", "--baseline", path)
    assert done.exit_code == 1, done.output
    report = (out / "regression.md").read_text()
    verdict = report.split("## Sequences")[0]
    assert "Gate: FAILED" in verdict
    for sequence in SEQUENCES:
        assert f"**worse**: {sequence} t_err_pct: " in verdict
    assert verdict.count("+100.0 %), over the 5 % allowed") == 2  # twice the baseline's t_err
    assert "r_err_deg_per_100m: " not in verdict and "ate_rmse_m: " not in verdict  # only what got worse is named
    assert "gate FAILED" in done.stdout and "worse: 04 t_err_pct" in done.stdout


def test_a_broken_sequence_is_reported_and_the_others_finish(world, ray_run):
    root = world["base"] / "broken"
    shutil.copytree(world["root"], root)  # keeps modification times: 04 stays cached
    scan = root / "sequences" / "01" / "velodyne" / "000005.bin"
    scan.write_bytes(scan.read_bytes()[:1001])
    out, baseline = world["base"] / "broken-out", world["base"] / "never.json"
    done = regress_here("--kitti-root", root, "--sequences", "01,04,05", "--out", out, "--cache-dir", ray_run["cache"],
                        "--executor", "ray", "--update-baseline", "--baseline", baseline)
    assert done.exit_code == 1, done.output
    document = json.loads((out / "regression.json").read_text())
    assert document["sequences"]["04"]["status"] == "ok"
    assert _metrics(document, "04") == _metrics(ray_run["document"], "04")
    assert "000005.bin" in document["sequences"]["01"]["error"]  # the truncated scan, named
    assert "no such sequence" in document["sequences"]["05"]["error"]
    report = (out / "regression.md").read_text()
    assert "## Failed sequences (2)" in report and "- **01**: " in report and "- **05**: " in report
    assert not baseline.exists()  # a baseline without 01 would stop gating it
    assert "baseline NOT updated" in done.stdout


@pytest.mark.slow
def test_local_pool_gives_ray_s_metrics_and_update_baseline_writes_a_passing_baseline(world, ray_run):
    out, cache, baseline = world["base"] / "local", world["base"] / "cache-local", world["base"] / "baselines" / "icp.json"
    done = regress_here("--kitti-root", world["root"], "--sequences", "01", "--out", out, "--cache-dir", cache,
                        "--jobs", "2", "--update-baseline", "--baseline", baseline)
    assert done.exit_code == 0, done.output
    document = json.loads((out / "regression.json").read_text())
    assert document["executor"] == {"kind": "local", "jobs": 2}
    assert document["sequences"]["01"]["cached_stages"] == "0/4"  # computed anew, in another process, from a cold cache
    assert _metrics(document, "01") == _metrics(ray_run["document"], "01")
    assert set(load_baseline(baseline).sequences) == {"01"}
    done = regress_here("--kitti-root", world["root"], "--sequences", "01", "--out", world["base"] / "local-again",
                        "--cache-dir", cache, "--executor", "ray", "--baseline", baseline)
    assert done.exit_code == 0, done.output
    assert "Gate: PASSED" in (world["base"] / "local-again" / "regression.md").read_text()


@pytest.mark.slow
def test_ray_by_address_passes_against_its_own_output(world, ray_run):
    out = world["base"] / "ray-again"
    done = regress("--kitti-root", world["root"], "--sequences", "01,04", "--out", out, "--cache-dir", ray_run["cache"],
                   "--executor", "ray", "--address", world["address"], "--baseline", ray_run["out"] / "regression.json")
    assert done.returncode == 0, done.stderr
    document = json.loads((out / "regression.json").read_text())
    assert document["executor"]["address"] == world["address"] and not document["executor"]["started_for_run"]
    assert document["baseline"]["passed"] is True and document["sequences"]["04"]["cached_stages"] == "4/4"
    assert "Gate: PASSED" in (out / "regression.md").read_text() and "gate passed" in done.stdout


@pytest.mark.parametrize(("args", "names"), [
    (["--kitti-root", "no/such/root"], "no/such/root: no such KITTI root folder"),
    (["--sequences", "00-x"], "--sequences: '00-x' is not a list"),
    (["--sequences", "05-02"], "--sequences: '05-02' is not a range"),
    (["--frames", "a:b"], "--frames"),
    (["--set", "icp_qe.no_such_key=1"], "unknown key icp_qe.no_such_key"),
    (["--pipeline", "nope"], "no such pipeline"),
    (["--tolerance", "-0.1"], "--tolerance"),
    (["--update-baseline"], "--update-baseline: needs --baseline"),
    (["--baseline", "missing.json"], "missing.json: no such baseline file"),
    (["--address", "localhost:1"], "--address: only applies to --executor ray"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, args, names):
    (tmp_path / "kitti" / "sequences").mkdir(parents=True)  # checked before any sequence is read
    root = [] if "--kitti-root" in args else ["--kitti-root", tmp_path / "kitti"]
    done = regress_here(*root, "--out", tmp_path / "out", *args)
    assert done.exit_code == 2, done.output
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and names in lines[0], done.stderr
    assert not (tmp_path / "out").exists()  # nothing ran


def test_an_unreachable_ray_address_exits_2_at_once(tmp_path):
    (tmp_path / "kitti" / "sequences").mkdir(parents=True)
    done = regress("--kitti-root", tmp_path / "kitti", "--out", tmp_path / "out", "--executor", "ray", "--address", "127.0.0.1:1")
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip() == "inaf-batch: error: --address: cannot reach a Ray head at 127.0.0.1:1: Connection refused"
    assert not (tmp_path / "out").exists()


def test_without_ray_the_error_says_how_to_install_it(monkeypatch):
    from inaf_batch.regression.executors import RAY_HINT, make_executor

    monkeypatch.setitem(sys.modules, "ray", None)  # what `import ray` meets where it is not installed
    with pytest.raises(InputError, match="pip install 'inaf-batch\\[ray\\]'") as caught:
        make_executor("ray").__enter__()
    assert str(caught.value) == f"--executor ray: {RAY_HINT}"


def test_a_malformed_baseline_names_the_file_and_line(tmp_path):
    path = tmp_path / "b.json"
    path.write_text('{"sequences": {\n"00": {"t_err_pct": }}}')
    with pytest.raises(InputError, match=r"b.json:2: not valid JSON"):
        load_baseline(path)
    path.write_text(json.dumps({"sequences": {"00": {"t_err_pct": "1.2"}}}))
    with pytest.raises(InputError, match=r"sequences.00.t_err_pct is '1.2', not a number"):
        load_baseline(path)


def test_parse_sequences():
    assert parse_sequences("00-10") == tuple(f"{i:02d}" for i in range(11))
    assert parse_sequences("04,06") == ("04", "06")
    assert parse_sequences("00-02,01,5") == ("00", "01", "02", "05")


@pytest.mark.parametrize(("baseline", "current", "verdict"), [
    (1.0, 1.05, Verdict.OK),  # exactly at the tolerance passes, float rounding notwithstanding
    (1.0, 1.0500001, Verdict.WORSE),
    (2.0, 0.5, Verdict.BETTER),
    (1.0, 0.95, Verdict.OK),
    (0.0, 0.0, Verdict.OK),
    (0.0, 1e-6, Verdict.WORSE),  # nothing is within 5 % of zero
    (None, 1.0, Verdict.NEW),
    (1.0, None, Verdict.MISSING),
    (None, None, Verdict.UNDEFINED),
])
def test_judge_at_the_edges(baseline, current, verdict):
    assert judge(baseline, current, 0.05) is verdict


def test_compare_gates_accuracy_reports_speed_and_survives_gaps():
    baseline = {"00": {"t_err_pct": 1.0, "r_err_deg_per_100m": 0.5, "ate_rmse_m": 2.0, "fps": 10.0},
                "01": {"t_err_pct": 1.0, "r_err_deg_per_100m": 0.5, "ate_rmse_m": 2.0},
                "02": {"t_err_pct": 3.0}}
    current = {"00": {"t_err_pct": 1.2, "r_err_deg_per_100m": 0.5, "ate_rmse_m": 1.0, "fps": 1.0},
               "01": {"t_err_pct": 1.0, "r_err_deg_per_100m": None, "ate_rmse_m": 2.0},
               "03": {"t_err_pct": 9.0, "r_err_deg_per_100m": 9.0, "ate_rmse_m": 9.0}}
    comparison = compare(current, baseline, tolerance=0.1)
    by = {(d.sequence, d.metric): d for d in comparison.deltas}
    assert by["00", "t_err_pct"].verdict is Verdict.WORSE and by["00", "t_err_pct"].relative == pytest.approx(0.2)
    assert by["00", "ate_rmse_m"].verdict is Verdict.BETTER
    assert by["00", "fps"].verdict is Verdict.INFO and by["00", "fps"].relative == pytest.approx(-0.9)  # 10x slower, not gated
    assert by["01", "r_err_deg_per_100m"].verdict is Verdict.MISSING
    assert {d.verdict for d in comparison.deltas if d.sequence == "03" and d.metric in GATED} == {Verdict.NEW}
    assert by["01", "fps"].delta is None
    assert [(d.sequence, d.metric) for d in comparison.failures] == [("00", "t_err_pct"), ("01", "r_err_deg_per_100m")]
    assert comparison.not_run == ("02",) and comparison.new == ("03",) and not comparison.passed
    assert compare(current, current, tolerance=0.0).passed


def test_aggregate_weights_t_err_by_segments():
    sequences = {
        "00": {"status": "ok", "t_err_pct": 1.0, "r_err_deg_per_100m": 0.1, "segments": 30, "ate_rmse_m": 1.0, "frames": 100, "path_length_m": 900.0},
        "01": {"status": "ok", "t_err_pct": 4.0, "r_err_deg_per_100m": 0.4, "segments": 10, "ate_rmse_m": 3.0, "frames": 50, "path_length_m": 300.0},
        "02": {"status": "ok", "t_err_pct": None, "r_err_deg_per_100m": None, "segments": 0, "ate_rmse_m": 5.0, "frames": 10, "path_length_m": 20.0},
        "03": {"status": "failed", "error": "x"},
    }
    a = aggregate(sequences, wall_s=16.0)
    assert a["t_err_pct"] == pytest.approx(1.75) and a["r_err_deg_per_100m"] == pytest.approx(0.175)
    assert a["t_err_pct_mean_of_sequences"] == pytest.approx(2.5)
    assert a["ate_rmse_m"] == pytest.approx(3.0) and a["frames"] == 160 and a["fps"] == 10.0
    assert (a["sequences_ok"], a["sequences_failed"], a["segments"]) == (3, 1, 40)
