"""The Parquet store on its own: real files on disk, real Parquet, corruption done with real bytes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pyarrow as pa
import pytest

from inaf_batch.engine import cache
from inaf_batch.engine.cache import CacheStore
from inaf_batch.errors import SchemaError
from inaf_batch.engine.schemas import load_schema

SCHEMA = load_schema("frame_errors")


def _table(n: int = 5) -> pa.Table:
    return pa.table(
        {
            "frame": pa.array(range(n), type=pa.int32()),
            "stamp": pa.array([0.1 * i for i in range(n)], type=pa.float64()),
            "rpe_trans_m": pa.array([0.01] * n, type=pa.float64()),
            "rpe_rot_deg": pa.array([0.1] * n, type=pa.float64()),
            "ate_m": pa.array([0.2] * n, type=pa.float64()),
        },
        schema=SCHEMA.arrow,
    )


def _write(store: CacheStore, key: str = "k1", rows: int = 5):
    with store.writer("metrics", key, SCHEMA) as writer:
        writer.write_table(_table(rows))
        writer.meta["answer"] = 42
        return writer.commit(seconds=0.5)


def test_hit_and_miss(tmp_path):
    store = CacheStore(tmp_path)
    assert store.lookup("metrics", "k1") is None
    _write(store)
    entry = store.lookup("metrics", "k1")
    assert entry is not None and entry.rows == 5 and entry.meta["answer"] == 42
    assert entry.read_table().equals(_table())
    assert store.lookup("metrics", "other") is None
    manifest = json.loads((entry.path / "manifest.json").read_text())
    assert manifest["files"]["table.parquet"]["sha256"] and manifest["schema"] == "frame_errors.v1"


def test_a_failing_stage_leaves_nothing(tmp_path):
    store = CacheStore(tmp_path)
    with pytest.raises(RuntimeError):
        with store.writer("metrics", "k1", SCHEMA) as writer:
            writer.write_table(_table())
            raise RuntimeError("stage failed half way")
    assert store.lookup("metrics", "k1") is None
    assert list((tmp_path / "metrics").iterdir()) == []


@pytest.mark.parametrize("exchange", [True, False], ids=["exchanged", "renamed-aside"])
def test_replacing_an_entry_leaves_only_the_new_one(tmp_path, monkeypatch, exchange):
    """Both ways of replacing: one exchanging rename, or (file systems without it) old aside first."""
    if exchange and not cache._RENAME_EXCHANGE_WORKS:
        pytest.skip("this file system cannot exchange two folders")
    monkeypatch.setattr(cache, "_RENAME_EXCHANGE_WORKS", exchange)
    store = CacheStore(tmp_path)
    old = _write(store, rows=5)
    new = _write(store, rows=7)
    assert new.path == old.path and store.lookup("metrics", "k1").rows == 7
    assert old.read_table().num_rows == 5  # the run holding the old entry still reads it whole
    assert sorted(p.name for p in (tmp_path / "metrics").iterdir()) == ["k1"]


def test_wrong_schema_is_refused(tmp_path):
    store = CacheStore(tmp_path)
    with pytest.raises(SchemaError, match="columns"):
        with store.writer("metrics", "k1", SCHEMA) as writer:
            writer.write_table(pa.table({"frame": pa.array([1], type=pa.int32())}))
    assert not store.contains("metrics", "k1")


@pytest.mark.parametrize("damage", ["flip_byte", "truncate", "drop_manifest"])
def test_a_damaged_entry_is_detected_and_removed(tmp_path, damage):
    store = CacheStore(tmp_path)
    entry = _write(store)
    table = entry.path / "table.parquet"
    time.sleep(0.01)  # the damage gets an mtime of its own, as a later writer's would
    if damage == "flip_byte":
        data = bytearray(table.read_bytes())
        data[len(data) // 2] ^= 0xFF
        table.write_bytes(bytes(data))
    elif damage == "truncate":
        table.write_bytes(table.read_bytes()[:-10])
    else:
        (entry.path / "manifest.json").unlink()
    assert store.verify(entry.path) is not None
    assert store.lookup("metrics", "k1") is None
    assert not entry.path.exists()


def test_an_entry_is_not_hashed_again_until_a_file_changes(tmp_path, monkeypatch):
    import inaf_batch.engine.cache as cache

    store = CacheStore(tmp_path)
    entry = _write(store)
    hashed: list[str] = []
    real = cache.file_sha256
    monkeypatch.setattr(cache, "file_sha256", lambda path: hashed.append(path.name) or real(path))
    assert store.lookup("metrics", "k1") is not None and not hashed  # hashed when committed: trusted
    (entry.path / cache.VERIFIED).unlink()
    assert store.lookup("metrics", "k1") is not None and hashed  # no record of a match: every file hashed
    hashed.clear()
    assert store.lookup("metrics", "k1") is not None and not hashed  # unchanged since: trusted
    table = entry.path / "table.parquet"
    data = bytearray(table.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, new mtime and ctime
    time.sleep(0.01)
    table.write_bytes(bytes(data))
    assert store.lookup("metrics", "k1") is None and hashed  # hashed again, found damaged, removed
    assert not entry.path.exists()


def test_gc_removes_leftovers_of_dead_runs(tmp_path):
    store = CacheStore(tmp_path)
    _write(store)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    leftover = tmp_path / "metrics" / f".tmp-k2-{dead.stdout.strip()}-abcdef12"
    leftover.mkdir()
    (leftover / "table.parquet").write_bytes(b"half")
    live = tmp_path / "metrics" / f".tmp-k3-{os.getpid()}-abcdef12"
    live.mkdir()
    removed = store.gc()
    assert leftover in removed and live not in removed and not leftover.exists()
    assert store.lookup("metrics", "k1") is not None
    old = store.entry_path("metrics", "k1")
    os.utime(old, (time.time() - 10 * 86400,) * 2)
    assert store.gc(older_than_days=5) == [old]


_HOLD_LOCK = """
import sys, time
from inaf_batch.engine.cache import CacheStore
store = CacheStore(sys.argv[1])
with store.lock("metrics", "k1"):
    print("locked", flush=True)
    time.sleep(1.5)
"""


def test_lock_keeps_a_second_writer_waiting(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", _HOLD_LOCK, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "locked"
    started = time.perf_counter()
    with CacheStore(tmp_path).lock("metrics", "k1"):
        waited = time.perf_counter() - started
    holder.wait()
    assert waited > 0.5


def test_streaming_an_entry_holds_one_row_group_not_the_whole_table(tmp_path):
    """A long drive's scans are read a row group at a time: memory must not grow with the table
    (with Parquet's pre-buffering, 64 row groups of 1 MiB came to 64 MiB held by the end)."""
    import numpy as np

    from inaf_batch.stages.ingest import scans_batch
    from inaf_batch.sources.base import Scan

    store = CacheStore(tmp_path)
    rng = np.random.default_rng(0)
    with store.writer("ingest", "k1", load_schema("scans")) as writer:
        table = writer.table(row_group_rows=1)
        for frame in range(64):  # one 64k-point scan a row group: 1 MiB of x, y, z, intensity
            table.write(scans_batch([Scan(frame, 0.1 * frame, rng.normal(size=(65536, 4)).astype(np.float32), None)], [None]))
        entry = writer.commit(seconds=1.0)
    start, peak = pa.total_allocated_bytes(), 0
    for batch in entry.iter_batches(columns=["x", "y", "z"], batch_size=1):
        peak = max(peak, pa.total_allocated_bytes() - start)
    assert peak < 8 * 2**20, f"{peak / 2**20:.0f} MiB held while streaming"
