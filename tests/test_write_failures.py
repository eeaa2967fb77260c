"""Writes that fail, for real: a read-only cache, a read-only --out, and a full disk (a file-size
limit, RLIMIT_FSIZE, on the run's process: its writes fail with EFBIG as they would with ENOSPC).
Each gives one clean error line and leaves no partial cache entry and no partial output file.

Exit codes follow the CLI's convention: a cache that cannot be written is a CacheError (exit 1,
like any environment problem); an --out that cannot be written is the user's path (exit 2).

Read-only is chmod for a normal user; root ignores modes, so as root the folder is bind-mounted
read-only in a private mount namespace (`unshare --mount`), and where neither works the test is
skipped rather than faked."""

from __future__ import annotations

import functools
import os
import resource
import shutil
import signal
import subprocess
from pathlib import Path

import pytest

from inaf_batch.engine.cache import CacheStore

from .faults import cli, command, copy_drive, environment, error_line

FRAMES = 3


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    return copy_drive(tmp_path_factory.mktemp("drive") / "kitti", FRAMES)


@pytest.fixture(scope="module")
def filled_cache(tmp_path_factory, drive):
    """A cache holding every stage of the drive's run."""
    cache = tmp_path_factory.mktemp("filled") / "cache"
    done = cli("run", "--pipeline", "icp", "--input", drive, "--out", cache.parent / "out", "--cache-dir", cache)
    assert done.returncode == 0, done.stderr
    return cache


def _mount_read_only(folder: Path) -> list[str]:
    return ["unshare", "--mount", "sh", "-c", 'mount --bind "$0" "$0" && mount -o remount,bind,ro "$0" "$0" && exec "$@"', str(folder)]


@functools.cache
def _read_only_way(probe_root: str) -> str | None:
    """'chmod' or 'mount' where it really stops writes, else None."""
    probe = Path(probe_root) / "read-only-probe"
    probe.mkdir(exist_ok=True)
    if os.geteuid() != 0:
        probe.chmod(0o555)
        try:
            (probe / "x").touch()
        except PermissionError:
            return "chmod"
        finally:
            probe.chmod(0o755)
        return None
    if shutil.which("unshare") is None:
        return None
    check = subprocess.run([*_mount_read_only(probe), "sh", "-c", f'! touch "{probe}/x"'], capture_output=True)
    return "mount" if check.returncode == 0 and not (probe / "x").exists() else None


def _run_read_only(folder: Path, *args: object) -> subprocess.CompletedProcess:
    """The CLI with `folder` read-only for it."""
    way = _read_only_way(str(folder.parent))
    if way is None:
        pytest.skip("no way to make a folder read-only here (root without mount namespaces?)")
    if way == "mount":
        return subprocess.run([*_mount_read_only(folder), *command(*args)], capture_output=True, text=True, timeout=300, env=environment())
    folder.chmod(0o555)
    try:
        return cli(*args)
    finally:
        folder.chmod(0o755)


def _with_file_size_limit(limit: int, *args: object) -> subprocess.CompletedProcess:
    def limited() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG instead of killing
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return subprocess.run(command(*args), capture_output=True, text=True, timeout=300, env=environment(), preexec_fn=limited)


def _no_partial_entry(cache: Path) -> CacheStore:
    store = CacheStore(cache)
    assert not list(store.leftovers())
    assert all(store.verify(path) is None for _, _, path in store.entries())
    return store


def _no_partial_file(out: Path) -> None:
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]  # no temporary file left
    assert not (out / "manifest.json").exists()  # written last: a reader knows the outputs are incomplete


def test_read_only_cache(drive, tmp_path):
    cache, out = tmp_path / "cache", tmp_path / "out"
    cache.mkdir()
    done = _run_read_only(cache, "run", "--pipeline", "icp", "--input", drive, "--out", out, "--cache-dir", cache)
    line = error_line(done.stderr)
    assert done.returncode == 1 and line.startswith(f"inaf-batch: error: {cache}/ingest: cannot write the cache ("), line
    assert list(cache.iterdir()) == [] and not out.exists()


def test_read_only_out(drive, filled_cache, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    done = _run_read_only(out, "run", "--pipeline", "icp", "--input", drive, "--out", out, "--cache-dir", filled_cache)
    line = error_line(done.stderr)
    assert done.returncode == 2 and line.startswith(f"inaf-batch: error: {out}/trajectory_kitti.txt: cannot be written ("), line
    assert list(out.iterdir()) == []
    assert len(list(_no_partial_entry(filled_cache).entries())) == 4


def test_disk_full_while_writing_the_cache(drive, tmp_path):
    cache, out = tmp_path / "cache", tmp_path / "out"
    done = _with_file_size_limit(200_000, "run", "--pipeline", "icp", "--input", drive, "--out", out, "--cache-dir", cache)  # a scan is 2 MB
    line = error_line(done.stderr)
    assert done.returncode == 1 and line.startswith(f"inaf-batch: error: {cache}/ingest: writing the ingest entry failed ("), line
    assert "File too large" in line
    assert list(_no_partial_entry(cache).entries()) == [] and not out.exists()


def test_disk_full_while_writing_the_outputs(drive, filled_cache, tmp_path):
    # A limit above every file written before the plot and below the plot: the plot's write fails.
    written = {p.name: p.stat().st_size for p in (filled_cache.parent / "out").iterdir()}
    limit = max(size for name, size in written.items() if name not in ("trajectory.png", "manifest.json")) + 1
    assert limit < written["trajectory.png"]
    out = tmp_path / "out"
    done = _with_file_size_limit(limit, "run", "--pipeline", "icp", "--input", drive, "--out", out, "--cache-dir", filled_cache)
    line = error_line(done.stderr)
    assert done.returncode == 2 and line.startswith(f"inaf-batch: error: {out}/trajectory.png: cannot be written (File too large)"), line
    _no_partial_file(out)
    assert (out / "trajectory_kitti.txt").is_file()  # the files before it are whole
    assert len(list(_no_partial_entry(filled_cache).entries())) == 4
