"""Content-addressed store of stage outputs: one folder per (stage, key) with Parquet files and a
manifest of their sizes and checksums.

The store is shared by every run that points at it, on one host or several (shared storage):

- An entry is written under a temporary name and renamed into place once complete; one that is
  already there is exchanged with it in the same rename (renameat2), then removed. A run that
  found the entry holds its folder and files open (`_Pinned`) from validation on, so it reads the
  entry it validated to the end, whoever replaces or removes it meanwhile; a run arriving during a
  replacement finds the old entry or the new one, never a mix. A SIGKILL at any point leaves the old entry or the new one in
  place, plus temporary folders for gc. (Where the file system cannot exchange two folders in one
  rename, the old one is renamed aside first: for that instant a run finds none.)
- A lock file per key (flock) keeps two runs from computing one key at once; `gc` takes it without
  waiting before it removes anything of that key, and skips the key when a run holds it.
- A temporary folder has an owner record beside it (`Owner`: host, pid, the pid's start time, its
  pid namespace) whose mtime its process refreshes. `gc` leaves the folder alone while the writer
  lives: on this host, while the pid runs with the recorded start time (a reused pid has
  another); from another host, until the record has not been refreshed for `lock_ttl()` seconds.
- An entry whose files do not match its manifest is removed and recomputed, never trusted.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import functools
import hashlib
import json
import math
import os
import shutil
import socket
import stat
import threading
import time
import uuid
import weakref
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from inaf_batch import __version__
from inaf_batch.errors import CacheError
from inaf_batch.engine.schemas import TableSchema, check, load_schema

MANIFEST = "manifest.json"
VERIFIED = ".verified.json"  # each file's size, mtime, ctime and inode when its checksum last matched
TABLE = "table.parquet"
_TMP_PREFIX = ".tmp-"  # every folder that is no entry: a writer's `.tmp-KEY-PID-RANDOM`, or set aside
_ASIDE_KINDS = ("old-", "corrupt-")  # `.tmp-old-KEY-RANDOM`: replaced or removed, read by nobody by name
_OWNER_PREFIX = ".owner-"  # `.owner-KEY-PID-RANDOM`: the owner record of `.tmp-KEY-PID-RANDOM`
LOCK_TTL_S = 600.0  # default of $INAF_CACHE_LOCK_TTL
_LOOKUP_ATTEMPTS = 3  # an entry replaced while it is validated is looked up again
# Opening /proc/self/fd/N opens the very file that descriptor N holds, renamed or unlinked since.
_FD_DIR = next((d for d in ("/proc/self/fd", "/dev/fd") if os.path.isdir(d)), None)


def default_cache_dir() -> Path:
    return Path(os.environ.get("INAF_CACHE_DIR", ".inaf-cache"))


def lock_ttl() -> float:
    """Seconds `gc` still takes a writer on another host for alive after its last heartbeat
    ($INAF_CACHE_LOCK_TTL, default 600; writers refresh theirs every tenth of it)."""
    text = os.environ.get("INAF_CACHE_LOCK_TTL")
    if text is None:
        return LOCK_TTL_S
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise CacheError(f"INAF_CACHE_LOCK_TTL={text!r}: not a positive number of seconds")
    return value


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        while chunk := handle.read(1 << 22):
            digest.update(chunk)
    return digest.hexdigest()


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _close_fds(dir_fd: int, files: dict[str, int]) -> None:
    for fd in [*files.values(), dir_fd]:
        with contextlib.suppress(OSError):
            os.close(fd)


class _Pinned:
    """An entry's folder and files held open. Validation reads through these descriptors and so do
    the reads after it: renaming the folder aside and unlinking its files (a replacement, gc) takes
    nothing from a reader that holds them, since an open file outlives its name."""

    def __init__(self, folder: Path, dir_fd: int) -> None:
        self.folder = folder  # where it was opened (messages, and a fallback without /proc)
        self.dir_fd = dir_fd
        self.manifest: dict[str, Any] = {}
        self.files: dict[str, int] = {}
        self.stats: dict[str, os.stat_result] = {}  # the manifest's and every file's, as opened
        self.close = weakref.finalize(self, _close_fds, dir_fd, self.files)
        self.problem = self._load()  # None when every file is there with its manifest's size

    @classmethod
    def open(cls, path: Path) -> _Pinned | None:
        """None when there is no folder at `path` (or none this process may read: not an entry to it)."""
        try:
            dir_fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
        except OSError:
            return None
        return cls(path, dir_fd)

    def _load(self) -> str | None:
        try:
            with os.fdopen(os.open(MANIFEST, os.O_RDONLY, dir_fd=self.dir_fd), "rb") as handle:
                self.stats[MANIFEST] = os.fstat(handle.fileno())
                manifest = json.loads(handle.read())
            sizes = {str(name): int(info["bytes"]) for name, info in manifest["files"].items()}
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return "missing or unreadable manifest"
        self.manifest = manifest
        for name, size in sizes.items():
            if "/" in name or name in (".", ".."):
                return f"{name}: not a file of the entry"
            try:
                fd = os.open(name, os.O_RDONLY, dir_fd=self.dir_fd)
            except OSError:
                return f"{name} is missing"
            self.files[name] = fd
            self.stats[name] = st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode):
                return f"{name} is missing"
            if st.st_size != size:
                return f"{name} has {st.st_size} bytes, the manifest says {size}"
        return None

    def path_of(self, name: str) -> Path:
        """A path that opens the held file itself, wherever its name has gone."""
        if _FD_DIR is None or name not in self.files:
            return self.folder / name
        return Path(f"{_FD_DIR}/{self.files[name]}")

    def mismatch(self) -> str | None:
        """What does not match its checksum, if anything (every file read whole)."""
        for name, info in self.manifest["files"].items():
            if file_sha256(self.path_of(name)) != info["sha256"]:
                return f"{name} does not match its checksum"
        return None

    def still_at(self, path: Path) -> bool:
        """Whether `path` still names this folder (not replaced, not removed)."""
        try:
            here, held = os.stat(path), os.fstat(self.dir_fd)
        except OSError:
            return False
        return (here.st_dev, here.st_ino) == (held.st_dev, held.st_ino)

    def touch(self) -> None:
        """Marks the folder used, for `cache gc --older-than`."""
        with contextlib.suppress(OSError, NotImplementedError):
            os.utime(self.dir_fd if os.utime in os.supports_fd else self.folder)


@dataclass(frozen=True)
class CacheEntry:
    """A complete, verified entry. Its files are held open (`_pinned`) from validation on, so they
    read as validated even if another run replaces or removes the entry meanwhile."""

    stage: str
    key: str
    path: Path
    manifest: dict[str, Any]
    _pinned: _Pinned | None = field(default=None, compare=False, repr=False)

    @property
    def meta(self) -> dict[str, Any]:
        return self.manifest.get("meta", {})

    @property
    def rows(self) -> int:
        return int(self.manifest["rows"])

    @property
    def schema(self) -> TableSchema:
        name, version = self.manifest["schema"].rsplit(".v", 1)
        return load_schema(name, int(version))

    def parquet(self) -> pq.ParquetFile:
        source = self._pinned.path_of(TABLE) if self._pinned is not None else self.path / TABLE
        # pre_buffer off: with it, iter_batches kept every row group it had read buffered, so reading
        # a 500-scan entry grew to 500 MiB (4.6 GB for 4,541 scans) instead of one row group's 30
        handle = pq.ParquetFile(source, pre_buffer=False)
        expected = self.schema.arrow
        if not handle.schema_arrow.remove_metadata().equals(expected.remove_metadata()):
            raise CacheError(f"{self.path / TABLE}: schema does not match {self.schema.tag}")
        return handle

    def read_table(self, columns: list[str] | None = None) -> pa.Table:
        return self.parquet().read(columns=columns)

    def iter_batches(self, columns: list[str] | None = None, batch_size: int = 8) -> Iterator[pa.RecordBatch]:
        """Stream the table a few rows at a time: scans never have to sit in memory together."""
        yield from self.parquet().iter_batches(batch_size=batch_size, columns=columns)


def _split_columns(schema: pa.Schema) -> list[str] | bool:
    """Columns whose values byte-stream-split encoding accepts (numbers, not strings or bools)."""
    def numeric(t: pa.DataType) -> bool:
        while pa.types.is_list(t) or pa.types.is_fixed_size_list(t):
            t = t.value_type
        return pa.types.is_floating(t) or pa.types.is_integer(t)

    names = [f.name for f in schema if numeric(f.type)]
    return True if len(names) == len(schema) else names


class TableWriter:
    """Streams record batches of one schema into the entry's Parquet file, checked batch by batch.

    Encoding and compressing a row group happens on a writer thread (pyarrow releases the GIL),
    so the stage builds the next row group meanwhile; at most one waits to be written."""

    def __init__(self, path: Path, schema: TableSchema, row_group_rows: int, listener: Callable[[pa.Table], None] | None = None) -> None:
        self._schema = schema
        self._listener = listener  # sees each checked row group (a downstream stage streaming it)
        self._row_group_rows = row_group_rows
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="parquet-writer")
        self._pending: Future | None = None
        self._writer = pq.ParquetWriter(
            path,
            schema.arrow,
            compression="zstd",
            compression_level=1,
            use_dictionary=False,
            use_byte_stream_split=_split_columns(schema.arrow),  # float columns compress far better split by byte
            write_statistics=False,
        )
        self.rows = 0

    def write(self, table: pa.Table | pa.RecordBatch) -> None:
        if isinstance(table, pa.RecordBatch):
            table = pa.Table.from_batches([table])
        table = table.replace_schema_metadata(self._schema.arrow.metadata)
        check(table, self._schema, "output")
        self._wait()
        self._pending = self._pool.submit(self._writer.write_table, table, row_group_size=self._row_group_rows)
        self.rows += table.num_rows
        if self._listener is not None:
            self._listener(table)

    def _wait(self) -> None:
        if self._pending is not None:
            pending, self._pending = self._pending, None
            pending.result()  # the writer thread's error, if any, is raised here

    def close(self) -> None:
        try:
            self._wait()
        finally:
            self._pool.shutdown(wait=True)
            self._writer.close()

    def abort(self) -> None:
        with contextlib.suppress(Exception):
            self.close()


@dataclass
class EntryWriter:
    """Collects one entry in a temporary folder; `commit` makes it visible atomically. Commit under
    `CacheStore.lock(stage, key)`, as `dag.run` does: gc then leaves the key alone meanwhile."""

    store: "CacheStore"
    stage: str
    key: str
    schema: TableSchema
    tmp: Path
    meta: dict[str, Any] = field(default_factory=dict)
    listener: Callable[[pa.Table], None] | None = None
    _table: TableWriter | None = None

    def table(self, row_group_rows: int = 8) -> TableWriter:
        if self._table is None:
            self._table = TableWriter(self.tmp / TABLE, self.schema, row_group_rows, self.listener)
        return self._table

    def write_table(self, table: pa.Table) -> None:
        self.table(row_group_rows=max(1, table.num_rows)).write(table)

    def abort(self) -> None:
        if self._table is not None:
            self._table.abort()

    def commit(self, seconds: float, wait_seconds: float = 0.0) -> CacheEntry:
        writer = self.table()
        writer.close()
        files = {}
        for item in sorted(self.tmp.iterdir()):
            files[item.name] = {"bytes": item.stat().st_size, "sha256": file_sha256(item)}
        manifest = {
            "stage": self.stage,
            "key": self.key,
            "schema": self.schema.tag,
            "rows": writer.rows,
            "files": files,
            "meta": self.meta,
            "seconds": round(seconds, 6),  # the stage's own compute time
            "wait_seconds": round(wait_seconds, 6),  # blocked on a streamed partner meanwhile
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "inaf_batch": __version__,
        }
        manifest_path = self.tmp / MANIFEST
        text = json.dumps(manifest, indent=1, sort_keys=True)
        manifest_path.write_text(text)
        manifest = json.loads(text)  # as `lookup` reads it back: a computed entry and a cached one give the same outputs
        for item in self.tmp.iterdir():
            with item.open("rb") as handle:
                os.fsync(handle.fileno())
        _fsync_dir(self.tmp)
        pinned = _Pinned.open(self.tmp)  # held across the rename: this run reads what it wrote, whoever replaces it
        # the checksums were just taken from these very files: the next run's lookup need not read
        # a multi-GB scans table whole again to learn that (a later change still makes it hash)
        _remember_verified(pinned)
        final = self.store.entry_path(self.stage, self.key)
        _swap_in(self.tmp, final)
        _fsync_dir(final.parent)
        return CacheEntry(self.stage, self.key, final, manifest, pinned)


def _set_aside(path: Path, kind: str) -> Path | None:
    """Renames a folder out of readers' way (one rename: they find all of it or none); None if absent."""
    aside = path.with_name(f"{_TMP_PREFIX}{kind}{path.name}-{uuid.uuid4().hex[:8]}")
    try:
        os.rename(path, aside)
    except FileNotFoundError:
        return None
    return aside


def _remove(path: Path, kind: str) -> None:
    aside = _set_aside(path, kind)
    if aside is not None:
        shutil.rmtree(aside, ignore_errors=True)


def _swap_in(tmp: Path, final: Path) -> None:
    """Moves a complete entry to `final`. An entry already there is exchanged with it in one
    renameat2 where the kernel and file system offer one, so `final` is never missing; elsewhere it
    is first renamed aside whole, then the new one renamed in. Either way the old entry is then
    removed (readers holding it keep their open files)."""
    for _ in range(5):
        if _exchange(tmp, final):
            shutil.rmtree(tmp, ignore_errors=True)  # the old entry, under the writer's temporary name
            return
        aside = None if _RENAME_EXCHANGE_WORKS else _set_aside(final, "old-")
        try:
            os.rename(tmp, final)
            return
        except OSError as exc:
            if exc.errno not in (errno.ENOTEMPTY, errno.EEXIST):
                raise
            # another writer, not holding the key's lock, put its entry there in between: again
        finally:
            if aside is not None:
                shutil.rmtree(aside, ignore_errors=True)
    raise CacheError(f"{final}: other writers keep replacing this entry")


_RENAME_EXCHANGE = 2  # linux/fs.h
_AT_FDCWD = -100  # paths relative to the working directory
_libc = None
with contextlib.suppress(OSError):
    _libc = ctypes.CDLL(None, use_errno=True)
_renameat2 = getattr(_libc, "renameat2", None)
_RENAME_EXCHANGE_WORKS = _renameat2 is not None  # until a file system answers that it cannot


def _exchange(tmp: Path, final: Path) -> bool:
    """Swaps the two folders atomically; False where `final` is absent or the swap is unsupported."""
    global _RENAME_EXCHANGE_WORKS
    if not _RENAME_EXCHANGE_WORKS:
        return False
    if _renameat2(_AT_FDCWD, os.fsencode(tmp), _AT_FDCWD, os.fsencode(final), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code == errno.ENOENT and tmp.exists():
        return False  # nothing to replace: a plain rename puts the entry in
    if code in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
        _RENAME_EXCHANGE_WORKS = False  # e.g. an NFS mount: fall back to renaming aside
        return False
    raise OSError(code, os.strerror(code), str(final))


class CacheStore:
    def __init__(self, root: Path | str, verify_checksums: bool = True) -> None:
        self.root = Path(root)
        self.verify_checksums = verify_checksums

    def entry_path(self, stage: str, key: str) -> Path:
        return self.root / stage / key

    def lookup(self, stage: str, key: str) -> CacheEntry | None:
        """The entry if it is complete and intact; a damaged one is removed so it gets recomputed.
        What is validated is held open in the entry returned (see `_Pinned`)."""
        path = self.entry_path(stage, key)
        for _ in range(_LOOKUP_ATTEMPTS):
            pinned = _Pinned.open(path)
            if pinned is None:
                return None
            # Hashing a multi-GB scans entry on every run would cost more than a backend re-run: a
            # file whose stat is as it was when its checksum last matched is not hashed again (a
            # write, truncation or replacement changes mtime or ctime); `cache verify` always hashes.
            full = pinned.problem is None and self.verify_checksums and not _unchanged_since_verified(pinned)
            problem = pinned.problem or (pinned.mismatch() if full else None)
            if problem is None:
                if full:
                    _remember_verified(pinned)
                pinned.touch()
                return CacheEntry(stage, key, path, pinned.manifest, pinned)
            if pinned.still_at(path):
                self._discard(path, pinned)
                pinned.close()
                return None
            pinned.close()  # replaced or removed while being read: not damaged, look again
        return None

    def contains(self, stage: str, key: str) -> bool:
        """A cheap look (manifest and sizes); `lookup` verifies checksums before an entry is read."""
        return self._check(self.entry_path(stage, key), full=False) is None

    def verify(self, entry_path: Path) -> str | None:
        """None when the entry is intact, else what is wrong with it."""
        return self._check(entry_path, full=True)

    @staticmethod
    def _check(path: Path, full: bool) -> str | None:
        """What is wrong with the entry at `path`; one replaced while it is read is read again."""
        problem = "missing or unreadable manifest"
        for _ in range(_LOOKUP_ATTEMPTS):
            pinned = _Pinned.open(path)
            if pinned is None:
                return problem
            try:
                problem = pinned.problem or (pinned.mismatch() if full else None)
                if problem is None or pinned.still_at(path):
                    return problem
            finally:
                pinned.close()
        return problem

    def _discard(self, path: Path, pinned: _Pinned) -> None:
        """Removes a damaged entry, under its key's lock, unless another run has replaced it since
        it was found damaged (the new entry is not this one to judge)."""
        try:
            with self.lock(path.parent.name, path.name):
                if pinned.still_at(path):
                    _remove(path, "corrupt-")
        except CacheError:
            pass  # a read-only cache: the entry stays, and misses every time

    @contextlib.contextmanager
    def lock(self, stage: str, key: str, wait: bool = True) -> Iterator[bool]:
        """Exclusive lock on one key across processes (flock on `STAGE/KEY.lock`; on shared storage
        it spans hosts where the file system shares flock, as NFSv4, CephFS and Lustre with -o flock
        do). A second run waits, then finds the entry. With wait=False, yields False at once when
        another holds it. Re-entrant in one thread: a run that holds it may look the key up."""
        folder = self.root / stage
        path = folder / f"{key}.lock"
        name = os.path.abspath(path)
        held = _HELD.depth
        if name in held:
            held[name] += 1
            try:
                yield True
            finally:
                held[name] -= 1
            return
        try:
            folder.mkdir(parents=True, exist_ok=True)
            handle = open(path, "a+")
        except OSError as exc:
            raise CacheError(f"{folder}: cannot write the cache ({exc.strerror})") from None
        with handle:
            if not _flock(handle.fileno(), wait):
                yield False
                return
            held[name] = 1
            try:
                yield True
            finally:
                del held[name]
                fcntl.flock(handle.fileno(), fcntl.LOCK_UN)

    @contextlib.contextmanager
    def writer(self, stage: str, key: str, schema: TableSchema) -> Iterator[EntryWriter]:
        """A temporary entry; removed whole if the body raises, so no partial entry survives. Its
        owner record is written before the folder (gc never finds one of these without it) and kept
        fresh by this process until the body ends."""
        folder = self.root / stage
        token = f"{key}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        tmp, record = folder / f"{_TMP_PREFIX}{token}", folder / f"{_OWNER_PREFIX}{token}"
        _HEARTBEAT.add(record)  # first: a bad $INAF_CACHE_LOCK_TTL fails here, before anything is made
        try:
            try:
                folder.mkdir(parents=True, exist_ok=True)
                _write_owner(record)
                tmp.mkdir()
            except OSError as exc:
                raise CacheError(f"{folder}: cannot write the cache ({exc.strerror})") from None
            entry = EntryWriter(self, stage, key, schema, tmp)
            try:
                yield entry
            except OSError as exc:
                entry.abort()
                shutil.rmtree(tmp, ignore_errors=True)
                raise CacheError(f"{tmp.parent}: writing the {stage} entry failed ({exc.strerror or exc})") from None
            except BaseException:
                entry.abort()
                shutil.rmtree(tmp, ignore_errors=True)
                raise
        finally:
            _HEARTBEAT.discard(record)
            with contextlib.suppress(OSError):
                record.unlink()  # after the folder has gone (committed or removed), never before

    def _stage_dirs(self) -> list[Path]:
        if not self.root.is_dir():
            return []
        return sorted(p for p in self.root.iterdir() if p.is_dir())

    def entries(self) -> Iterator[tuple[str, str, Path]]:
        for stage_dir in self._stage_dirs():
            for entry in sorted(p for p in stage_dir.iterdir() if p.is_dir() and not p.name.startswith(_TMP_PREFIX)):
                yield stage_dir.name, entry.name, entry

    def leftovers(self) -> Iterator[Path]:
        """Temporary folders: runs writing, runs that died before committing, entries set aside."""
        for stage_dir in self._stage_dirs():
            yield from (p for p in stage_dir.iterdir() if p.is_dir() and p.name.startswith(_TMP_PREFIX))

    def gc(self, older_than_days: float | None = None, dry_run: bool = False, checksums: bool = True) -> list[Path]:
        """Remove what no run uses: temporary folders of writers that are gone, entries set aside,
        owner records of writers that are gone, damaged entries, and entries unused for the given days.

        A key's files are removed under its lock, taken without waiting: a key that a run holds
        (computing it, replacing it, validating it) is skipped, and so is a temporary folder whose
        owner lives (`owner_alive`). Lock files stay: unlinking one while a run waits on it would
        let a third run lock a new file and hold the key beside the second."""
        lock_ttl()  # a bad $INAF_CACHE_LOCK_TTL is reported before anything is judged by it
        cutoff = time.time() - older_than_days * 86400 if older_than_days is not None else None
        removed = [p for p in self.leftovers() if self._gc_leftover(p, dry_run)]
        removed += [p for p in self._orphan_records() if _gc_record(p, dry_run)]
        removed += [p for stage, key, p in self.entries() if self._gc_entry(stage, key, p, cutoff, checksums, dry_run)]
        return removed

    def _gc_leftover(self, path: Path, dry_run: bool) -> bool:
        """Removes one temporary folder unless its writer may live; True if it is (would be) gone."""
        token = path.name[len(_TMP_PREFIX):]
        if token.startswith(_ASIDE_KINDS):  # its readers hold its files open: nobody needs its name
            if not dry_run:
                shutil.rmtree(path, ignore_errors=True)
            return True
        record = path.with_name(_OWNER_PREFIX + token)
        if dry_run:
            return not _writer_alive(record, token)
        with self.lock(path.parent.name, token.rsplit("-", 2)[0], wait=False) as free:
            if not free or _writer_alive(record, token):
                return False
            shutil.rmtree(path, ignore_errors=True)
            with contextlib.suppress(OSError):
                record.unlink()  # after the folder: a gc killed in between leaves it a record to judge by
            return True

    def _orphan_records(self) -> Iterator[Path]:
        """Owner records without their folder: a writer about to make it, or one killed after its commit."""
        for stage_dir in self._stage_dirs():
            for record in sorted(stage_dir.glob(f"{_OWNER_PREFIX}*")):
                if not record.with_name(_TMP_PREFIX + record.name[len(_OWNER_PREFIX):]).exists():
                    yield record

    def _gc_entry(self, stage: str, key: str, path: Path, cutoff: float | None, checksums: bool, dry_run: bool) -> bool:
        """Removes an entry that is damaged or unused since `cutoff`, unless a run holds its key."""
        stale = cutoff is not None and _used_before(path, cutoff)
        pinned = None if stale else _Pinned.open(path)
        try:
            if not stale and not _damaged(pinned, path, checksums):
                return False
            if dry_run:
                return True
            with self.lock(stage, key, wait=False) as free:
                # judged again under the lock: a run may have used or replaced the entry since
                if not free or (stale and not _used_before(path, cutoff)) or (pinned is not None and not pinned.still_at(path)):
                    return False
                _remove(path, "old-")
                return True
        finally:
            if pinned is not None:
                pinned.close()


def _damaged(pinned: _Pinned | None, path: Path, checksums: bool) -> bool:
    """Whether the entry held is damaged and still the one at `path` (not a new one put there since)."""
    if pinned is None:
        return False
    problem = pinned.problem or (pinned.mismatch() if checksums else None)
    return problem is not None and pinned.still_at(path)


def _flock(fd: int, wait: bool) -> bool:
    """Takes the exclusive flock; False when another holds it and we are not to wait."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
    except BlockingIOError:
        return False
    return True


def _used_before(path: Path, cutoff: float | None) -> bool:
    try:
        return cutoff is not None and path.stat().st_mtime < cutoff
    except OSError:
        return False


def _signatures(pinned: _Pinned) -> dict[str, list[int]]:
    stats = {name: pinned.stats[name] for name in [MANIFEST, *pinned.manifest["files"]]}
    return {name: [st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino] for name, st in stats.items()}


def _unchanged_since_verified(pinned: _Pinned) -> bool:
    try:
        with os.fdopen(os.open(VERIFIED, os.O_RDONLY, dir_fd=pinned.dir_fd), "rb") as handle:
            return json.loads(handle.read()) == _signatures(pinned)
    except (OSError, ValueError, KeyError, TypeError):
        return False


def _remember_verified(pinned: _Pinned) -> None:
    """Best effort: a read-only cache is simply hashed again next time. Written through the folder
    held open, so it lands in the entry that was verified even if that one was replaced since."""
    tmp = f"{_TMP_PREFIX}{VERIFIED}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        text = json.dumps(_signatures(pinned))
        with os.fdopen(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644, dir_fd=pinned.dir_fd), "w") as handle:
            handle.write(text)
        os.replace(tmp, VERIFIED, src_dir_fd=pinned.dir_fd, dst_dir_fd=pinned.dir_fd)
    except (OSError, ValueError, KeyError, TypeError):
        with contextlib.suppress(OSError):
            os.unlink(tmp, dir_fd=pinned.dir_fd)


class _Held(threading.local):
    """The lock files this thread holds, with their depth: re-entering one must not wait on itself."""

    def __init__(self) -> None:
        self.depth: dict[str, int] = {}


_HELD = _Held()


# --- who owns a temporary folder, and whether it still runs --------------------------------------


@dataclass(frozen=True)
class Owner:
    """The process writing a temporary folder, as its owner record says: enough for gc on any host
    to tell whether it still runs."""

    host: str  # socket.gethostname()
    pid: int
    started: int | None  # the pid's start time (/proc/PID/stat, ticks after boot): a reused pid has another
    namespace: str | None  # boot id and pid namespace: a host name can hide several (a reboot, containers)

    @classmethod
    def me(cls) -> Owner:
        pid = os.getpid()
        return cls(socket.gethostname(), pid, process_start(pid), pid_namespace())

    @classmethod
    def parse(cls, text: str) -> Owner:
        """Raises ValueError when `text` is no owner record."""
        try:
            data = json.loads(text)
            started, namespace = data.get("started"), data.get("namespace")
            return cls(str(data["host"]), int(data["pid"]), None if started is None else int(started),
                       None if namespace is None else str(namespace))
        except (KeyError, TypeError, AttributeError) as exc:
            raise ValueError(f"not an owner record: {exc}") from None


def owner_alive(owner: Owner, heartbeat: float) -> bool:
    """Whether the writer of a record last refreshed at `heartbeat` (its mtime) may still run.

    Where its pid means something (this host, boot and pid namespace): while that pid runs with
    the recorded start time. Elsewhere a pid says nothing: while the heartbeat is younger than
    `lock_ttl()`."""
    here = pid_namespace()
    if owner.host != socket.gethostname() or (owner.namespace and here and owner.namespace != here):
        return time.time() - heartbeat < lock_ttl()
    if not pid_alive(owner.pid):
        return False
    started = process_start(owner.pid)
    return owner.started is None or started is None or started == owner.started  # unknown: alive


def _writer_alive(record: Path, token: str) -> bool:
    """Whether the writer of `.tmp-TOKEN` may still run, from its owner record `record`."""
    try:
        heartbeat = record.stat().st_mtime
    except FileNotFoundError:
        # no record: a folder made by hand, or by a version before owner records, on this host
        try:
            return pid_alive(int(token.rsplit("-", 2)[-2]))
        except (ValueError, IndexError):
            return False
    except OSError:
        return True  # cannot tell: leave it
    try:
        return owner_alive(Owner.parse(record.read_text()), heartbeat)
    except (OSError, ValueError):
        return time.time() - heartbeat < lock_ttl()  # being written, or torn: trust it for a while


def _gc_record(record: Path, dry_run: bool) -> bool:
    if _writer_alive(record, record.name[len(_OWNER_PREFIX):]):
        return False
    if not dry_run:
        with contextlib.suppress(OSError):
            record.unlink()
    return True


def _write_owner(record: Path) -> None:
    # one write: a SIGKILL can leave the record empty (created, not written), never half written;
    # gc trusts an empty one, whose writer it cannot judge, for lock_ttl()
    fd = os.open(record, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        os.write(fd, json.dumps(asdict(Owner.me()), sort_keys=True).encode())
    finally:
        os.close(fd)


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True  # someone else's process, or a number that is no pid: leave its files alone
    return True


def process_start(pid: int) -> int | None:
    """When the process started, in clock ticks after boot (/proc/PID/stat, field 22); None where
    that cannot be read (no such process, not Linux)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
        return int(text.rsplit(")", 1)[1].split()[19])  # after the command name, which may hold spaces
    except (OSError, ValueError, IndexError):
        return None


@functools.cache
def pid_namespace() -> str | None:
    """This machine's boot and pid namespace, where the pids of this process's host are numbered."""
    try:
        return f"{Path('/proc/sys/kernel/random/boot_id').read_text().strip()}/{os.readlink('/proc/self/ns/pid')}"
    except OSError:
        return None


class _Heartbeat:
    """Refreshes the mtime of this process's owner records every tenth of `lock_ttl()`, from a
    daemon thread that runs while there are records: gc on another host, where our pid means
    nothing, takes a fresh record for a live writer."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._records: set[Path] = set()
        self._thread: threading.Thread | None = None

    def add(self, record: Path) -> None:
        interval = lock_ttl() / 10  # read here: a bad $INAF_CACHE_LOCK_TTL fails the run, not the thread
        with self._lock:
            self._records.add(record)
            if self._thread is None:
                self._thread = threading.Thread(target=self._beat, args=(interval,), name="inaf-cache-heartbeat", daemon=True)
                self._thread.start()

    def discard(self, record: Path) -> None:
        with self._lock:
            self._records.discard(record)

    def _beat(self, interval: float) -> None:
        while True:
            time.sleep(interval)
            with self._lock:
                if not self._records:
                    self._thread = None
                    return
                records = list(self._records)
            for record in records:
                with contextlib.suppress(OSError):
                    os.utime(record)


_HEARTBEAT = _Heartbeat()


def _after_fork_in_child() -> None:
    # A forked child has neither the parent's threads nor its locks: nothing to beat for, nothing held.
    global _HEARTBEAT, _HELD
    _HEARTBEAT, _HELD = _Heartbeat(), _Held()


os.register_at_fork(after_in_child=_after_fork_in_child)
