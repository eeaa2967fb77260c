"""The store shared by several processes, for real: other processes (subprocesses running the
functions below) replace, write and read real Parquet entries while this one reads or runs gc.
Another host is a record naming another host (or this process calling itself another), a reused
pid is this process's pid with another start time."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import pyarrow as pa
import pytest

from inaf_batch.engine import cache
from inaf_batch.engine.cache import CacheStore, Owner, owner_alive, process_start
from inaf_batch.engine.schemas import load_schema

SCHEMA = load_schema("frame_errors")
REPO = Path(__file__).resolve().parents[1]
ROW_GROUP = 20


def _table(generation: int) -> pa.Table:
    """Generation g: 200 + g rows, every ate_m = g, so a reader can tell a mix of two."""
    n = 200 + generation
    return pa.table(
        {
            "frame": pa.array(range(n), type=pa.int32()),
            "stamp": pa.array([0.1 * i for i in range(n)], type=pa.float64()),
            "rpe_trans_m": pa.array([0.01] * n, type=pa.float64()),
            "rpe_rot_deg": pa.array([0.1] * n, type=pa.float64()),
            "ate_m": pa.array([float(generation)] * n, type=pa.float64()),
        },
        schema=SCHEMA.arrow,
    )


def _commit(store: CacheStore, generation: int, key: str = "k") -> None:
    with store.lock("metrics", key), store.writer("metrics", key, SCHEMA) as writer:
        table = writer.table(row_group_rows=ROW_GROUP)
        for batch in _table(generation).to_batches(max_chunksize=ROW_GROUP):
            table.write(batch)
        writer.meta["generation"] = generation
        writer.commit(seconds=0.0)


def _child(function: str, *args: object, **kwargs) -> subprocess.Popen:
    code = f"import sys; from tests.test_cache_concurrency import {function}; {function}(*sys.argv[1:])"
    return subprocess.Popen([sys.executable, "-c", code, *map(str, args)], cwd=REPO, text=True,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, **kwargs)


def _assert_no_leftovers(store: CacheStore) -> None:
    """No temporary folder, and no owner record but an empty one: a writer killed between creating
    its record and writing it leaves it so, and gc, not knowing whose it is, trusts it for a TTL."""
    assert not list(store.leftovers())
    assert all(record.stat().st_size == 0 for record in (store.root / "metrics").glob(".owner-*"))


# --- run in the other processes ----------------------------------------------------------------


def replace_forever(root: str, start: str = "1") -> None:
    """Commits generation after generation of one entry, as forced recomputes would."""
    store = CacheStore(root)
    generation = int(start)
    print("replacing", flush=True)
    while True:
        _commit(store, generation)
        generation += 1


def read_until(root: str, seconds: str) -> None:
    """Looks the entry up and streams it, a row group at a time, for `seconds`; prints what it saw."""
    store = CacheStore(root)
    seen = {"hits": 0, "misses": 0, "replaced_while_reading": 0, "generations": set(), "errors": []}
    print("reading", flush=True)
    deadline = time.monotonic() + float(seconds)
    while time.monotonic() < deadline:
        try:
            entry = store.lookup("metrics", "k")
            if entry is None:
                seen["misses"] += 1
                continue
            generation = entry.meta["generation"]
            rows, values = 0, set()
            for batch in entry.iter_batches(columns=["ate_m"], batch_size=ROW_GROUP):
                rows += batch.num_rows
                values |= set(batch.column(0).to_pylist())
                time.sleep(0.0005)  # the read spans replacements
            if rows != entry.rows or rows != 200 + generation or values != {float(generation)}:
                seen["errors"].append(f"generation {generation}: {rows} rows of {sorted(values)}, manifest {entry.rows} rows")
            seen["hits"] += 1
            seen["generations"].add(generation)
            with contextlib.suppress(OSError, ValueError):
                now = json.loads((entry.path / "manifest.json").read_text())["meta"]["generation"]
                seen["replaced_while_reading"] += now != generation
        except Exception as exc:  # noqa: BLE001 - any error at all is what the test looks for
            seen["errors"].append(repr(exc))
    seen["generations"] = len(seen["generations"])
    print(json.dumps(seen), flush=True)


def write_and_wait(root: str, locked: str) -> None:
    """Half writes an entry (holding its key's lock or not), waits for a line on stdin, commits."""
    store = CacheStore(root)
    with store.lock("metrics", "k") if locked == "1" else contextlib.nullcontext():
        with store.writer("metrics", "k", SCHEMA) as writer:
            table = writer.table(row_group_rows=ROW_GROUP)
            batches = _table(0).to_batches(max_chunksize=ROW_GROUP)
            table.write(batches[0])
            print("writing", flush=True)
            sys.stdin.readline()
            for batch in batches[1:]:
                table.write(batch)
            writer.commit(seconds=0.0)
    print("committed", flush=True)


# --- the tests ----------------------------------------------------------------------------------


def test_a_reader_sees_whole_entries_while_another_process_replaces_them(tmp_path):
    store = CacheStore(tmp_path)
    _commit(store, 0)
    writer = _child("replace_forever", tmp_path)
    try:
        assert writer.stdout.readline().strip() == "replacing"
        reader = _child("read_until", tmp_path, 2.0)
        assert reader.stdout.readline().strip() == "reading"
        seen = json.loads(reader.communicate(timeout=60)[0])
    finally:
        writer.kill()
        writer.wait()
    assert seen["errors"] == []
    assert seen["hits"] > 10 and seen["generations"] > 2 and seen["replaced_while_reading"] > 0, seen
    store.gc()  # the killed writer's folder and any entry set aside go; the entry stays whole
    _assert_no_leftovers(store)
    entry = store.lookup("metrics", "k")
    if entry is None:  # killed between renaming the old entry aside and the new one in
        assert not cache._RENAME_EXCHANGE_WORKS, "the exchanging rename left no entry"
    else:
        assert entry.read_table().column("ate_m").to_pylist() == [float(entry.meta["generation"])] * entry.rows


def test_a_replacer_killed_at_any_moment_leaves_a_whole_entry_or_none(tmp_path):
    store = CacheStore(tmp_path)
    for attempt in range(6):
        _commit(store, 0)
        writer = _child("replace_forever", tmp_path, 1)
        assert writer.stdout.readline().strip() == "replacing"
        time.sleep(0.05 + 0.04 * attempt)
        writer.send_signal(signal.SIGKILL)
        writer.wait()
        path = store.entry_path("metrics", "k")
        assert not path.exists() or store.verify(path) is None
        entry = store.lookup("metrics", "k")
        assert entry is not None or not cache._RENAME_EXCHANGE_WORKS  # only renaming aside leaves none
        if entry is not None:
            assert entry.read_table().equals(_table(entry.meta["generation"]))
        store.gc()
        _assert_no_leftovers(store)


@pytest.mark.parametrize("locked", [True, False], ids=["key-locked", "owner-record"])
def test_gc_leaves_the_files_of_a_writer_in_another_process(tmp_path, locked):
    """Held key: gc skips it even if the record looked dead (here forged so). Writer without the
    lock: its owner record (this host, its live pid and start time) keeps its folder."""
    store = CacheStore(tmp_path)
    writer = _child("write_and_wait", tmp_path, int(locked))
    try:
        assert writer.stdout.readline().strip() == "writing"
        (tmp,) = store.leftovers()
        record = tmp.with_name(".owner-" + tmp.name[len(".tmp-"):])
        expected = Owner(socket.gethostname(), writer.pid, process_start(writer.pid), cache.pid_namespace())
        assert Owner.parse(record.read_text()) == expected
        if locked:
            record.write_text(json.dumps({"host": "elsewhere.example", "pid": 1, "started": None, "namespace": None}))
            os.utime(record, (0, 0))
        assert store.gc() == [] and store.gc(dry_run=True) == ([tmp] if locked else [])
        assert tmp.is_dir() and (tmp / "table.parquet").stat().st_size > 0 and record.exists()
        writer.stdin.write("\n")
        writer.stdin.flush()
        assert writer.stdout.readline().strip() == "committed"
    finally:
        writer.kill()
        writer.wait()
    entry = store.lookup("metrics", "k")
    assert entry is not None and entry.read_table().num_rows == 200
    assert not list(store.leftovers()) and not record.exists()


def _leftover(store: CacheStore, token: str, owner: Owner, heartbeat: float) -> tuple[Path, Path]:
    tmp = store.root / "metrics" / f".tmp-{token}"
    tmp.mkdir(parents=True)
    (tmp / "table.parquet").write_bytes(b"half")
    record = tmp.with_name(f".owner-{token}")
    record.write_text(json.dumps(asdict(owner)))
    os.utime(record, (heartbeat, heartbeat))
    return tmp, record


def test_another_hosts_writer_lives_until_its_heartbeat_expires(tmp_path, monkeypatch):
    monkeypatch.setenv("INAF_CACHE_LOCK_TTL", "30")
    store = CacheStore(tmp_path)
    other = Owner("node-7.cluster.example", os.getpid(), process_start(os.getpid()), None)  # its pid means nothing here
    now = time.time()
    fresh = _leftover(store, "k1-4242-aaaaaaaa", other, now - 10)
    expired = _leftover(store, "k2-4242-bbbbbbbb", other, now - 60)
    record_only = store.root / "metrics" / ".owner-k3-4242-cccccccc"  # a writer about to make its folder
    record_only.write_text(json.dumps(asdict(other)))
    os.utime(record_only, (now - 10, now - 10))
    old_record_only = store.root / "metrics" / ".owner-k4-4242-dddddddd"
    old_record_only.write_text(json.dumps(asdict(other)))
    os.utime(old_record_only, (now - 60, now - 60))
    assert sorted(store.gc()) == sorted([expired[0], old_record_only])
    assert all(p.exists() for p in [*fresh, record_only]) and not any(p.exists() for p in [*expired, old_record_only])
    monkeypatch.setenv("INAF_CACHE_LOCK_TTL", "5")
    assert sorted(store.gc()) == sorted([fresh[0], record_only])
    monkeypatch.setenv("INAF_CACHE_LOCK_TTL", "soon")
    with pytest.raises(cache.CacheError, match="INAF_CACHE_LOCK_TTL"):
        cache.lock_ttl()


@pytest.mark.skipif(process_start(os.getpid()) is None, reason="no /proc/PID/stat start times here")
def test_a_reused_pid_is_a_dead_writer(tmp_path):
    store = CacheStore(tmp_path)
    me = Owner.me()
    reused = Owner(me.host, me.pid, me.started + 1, me.namespace)  # this pid, once another process's
    rebooted = Owner(me.host, me.pid, me.started, "another-boot/pid:[1]")
    assert owner_alive(me, heartbeat=0) and not owner_alive(reused, heartbeat=time.time())
    assert owner_alive(rebooted, heartbeat=time.time()) and not owner_alive(rebooted, heartbeat=0)  # judged by heartbeat
    live = _leftover(store, f"k1-{me.pid}-aaaaaaaa", me, 0)
    dead = _leftover(store, f"k2-{me.pid}-bbbbbbbb", reused, time.time())
    assert store.gc() == [dead[0]]
    assert all(p.exists() for p in live) and not any(p.exists() for p in dead)


def test_heartbeat_keeps_a_writer_alive_for_another_host(tmp_path, monkeypatch):
    """gc calling itself another host trusts only the writer's heartbeat: refreshed while the
    writer runs (every 0.1 s with a 1 s TTL), stale a TTL after it was killed."""
    monkeypatch.setenv("INAF_CACHE_LOCK_TTL", "1")
    store = CacheStore(tmp_path)
    writer = _child("write_and_wait", tmp_path, 0, env={**os.environ, "INAF_CACHE_LOCK_TTL": "1"})
    try:
        assert writer.stdout.readline().strip() == "writing"
        (tmp,) = store.leftovers()
        record = tmp.with_name(".owner-" + tmp.name[len(".tmp-"):])
        monkeypatch.setattr(socket, "gethostname", lambda: "gc-node.example")
        os.utime(record, (0, 0))  # as if its last beat were long ago
        assert store.gc(dry_run=True) == [tmp]
        deadline = time.monotonic() + 5
        while record.stat().st_mtime < time.time() - 1 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert store.gc() == [] and tmp.is_dir()  # beating again
        writer.kill()
        writer.wait()
        time.sleep(1.2)
        assert store.gc() == [tmp] and not list(store.leftovers()) and not record.exists()
    finally:
        writer.kill()
        writer.wait()


def test_an_entry_removed_under_a_reader_reads_to_the_end(tmp_path):
    store = CacheStore(tmp_path)
    _commit(store, 3)
    entry = store.lookup("metrics", "k")
    os.utime(entry.path, (0, 0))
    assert store.gc(older_than_days=1) == [entry.path] and not entry.path.exists()
    assert entry.read_table().column("ate_m").to_pylist() == [3.0] * 203
    _commit(store, 4)
    newer = store.lookup("metrics", "k")
    _commit(store, 5)  # replaced under the reader that holds generation 4
    assert [b.num_rows for b in newer.iter_batches(batch_size=ROW_GROUP)] == [ROW_GROUP] * 10 + [4]
    assert store.lookup("metrics", "k").meta["generation"] == 5
