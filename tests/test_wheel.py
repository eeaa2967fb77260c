"""The wheel as a user or a Ray worker installs it: built from the tree, unpacked on a path of its
own, run from a folder outside the repository. Pipelines, schemas, weights and the KITTI motion
profiles must all come from inside the package."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The wheel's files unpacked into a folder of their own (what `pip install` puts in
    site-packages), with the dependencies taken from this interpreter."""
    tree = tmp_path_factory.mktemp("tree") / "inaf-batch"  # a copy: setuptools' build/ would be left in the repository
    shutil.copytree(REPO, tree, symlinks=True, ignore=shutil.ignore_patterns(
        ".git", ".venv", "build", "dist", "out", ".inaf-cache", "__pycache__", "*.egg-info", ".pytest_cache", ".hypothesis"))
    built = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", str(tree), "-w", str(built)],
        check=True, capture_output=True, timeout=300,
    )
    (wheel,) = built.glob("inaf_batch-*.whl")
    site = tmp_path_factory.mktemp("site")
    with zipfile.ZipFile(wheel) as archive:
        archive.extractall(site)
    return site


def run_cli_from(site: Path, cwd: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(site)}
    code = "import sys, inaf_batch.cli; sys.argv[0] = 'inaf-batch'; inaf_batch.cli.main()"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=cwd, env=env, timeout=600)


def test_the_wheel_carries_its_data(installed):
    package = installed / "inaf_batch"
    assert {p.stem for p in (package / "pipelines").glob("*.toml")} >= {"icp", "inaf", "dl_pe", "direct", "attention", "icp_qe"}
    assert (package / "schemas" / "scans.v1.json").is_file()
    assert (package / "weights" / "inaf.pt").is_file()
    assert (package / "data" / "kitti_gt_poses" / "09.txt").is_file()


@pytest.mark.slow
@pytest.mark.parametrize("pipeline", ["icp", "inaf"])
def test_the_installed_wheel_runs_outside_the_repository(installed, kitti_copy, tmp_path, pipeline):
    root = kitti_copy(6)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    where = run_cli_from(installed, elsewhere, "--version")
    probe = subprocess.run(
        [sys.executable, "-c", "import inaf_batch; print(inaf_batch.__file__)"],
        capture_output=True, text=True, cwd=elsewhere, env={**os.environ, "PYTHONPATH": str(installed)}, check=True,
    )
    assert Path(probe.stdout.strip()).is_relative_to(installed), probe.stdout  # not the source tree
    assert where.returncode == 0, where.stderr
    done = run_cli_from(installed, elsewhere, "run", "--pipeline", pipeline, "--input", str(root), "--sequence", "00",
                          "--out", "out", "--cache-dir", "cache")
    assert done.returncode == 0, done.stderr
    metrics = json.loads((elsewhere / "out" / "metrics.json").read_text())
    assert metrics["frames"] == 6 and metrics["rpe_trans_m"] < 0.3
