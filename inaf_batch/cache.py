"""Content-addressed store of stage outputs: one folder per (stage, key) with Parquet files and a
manifest of their sizes and checksums.

An entry is written under a temporary name and renamed into place once complete, so a crash never
leaves a half entry where a reader would find it; a lock file keeps two runs from computing one key
at once; an entry whose files do not match its manifest is removed and recomputed, never trusted.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import time
import uuid
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from inaf_batch import __version__
from inaf_batch.errors import CacheError
from inaf_batch.schemas import TableSchema, check, load_schema

MANIFEST = "manifest.json"
VERIFIED = ".verified.json"  # each file's size, mtime, ctime and inode when its checksum last matched
TABLE = "table.parquet"
_TMP_PREFIX = ".tmp-"


def default_cache_dir() -> Path:
    return Path(os.environ.get("INAF_CACHE_DIR", ".inaf-cache"))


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


@dataclass(frozen=True)
class CacheEntry:
    """A complete, verified entry."""

    stage: str
    key: str
    path: Path
    manifest: dict[str, Any]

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
        # pre_buffer off: with it, iter_batches kept every row group it had read buffered, so reading
        # a 500-scan entry grew to 500 MiB (4.6 GB for 4,541 scans) instead of one row group's 30
        handle = pq.ParquetFile(self.path / TABLE, pre_buffer=False)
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
    """Collects one entry in a temporary folder; `commit` makes it visible atomically."""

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

    def commit(self, seconds: float) -> CacheEntry:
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
            "seconds": round(seconds, 6),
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
        final = self.store.entry_path(self.stage, self.key)
        if final.exists():  # a forced recompute replaces the old entry
            shutil.rmtree(final)
        os.rename(self.tmp, final)
        _fsync_dir(final.parent)
        return CacheEntry(self.stage, self.key, final, manifest)


class CacheStore:
    def __init__(self, root: Path | str, verify_checksums: bool = True) -> None:
        self.root = Path(root)
        self.verify_checksums = verify_checksums

    def entry_path(self, stage: str, key: str) -> Path:
        return self.root / stage / key

    def lookup(self, stage: str, key: str) -> CacheEntry | None:
        """The entry if it is complete and intact; a damaged one is removed so it gets recomputed."""
        path = self.entry_path(stage, key)
        if not path.is_dir():
            return None
        # Hashing a multi-GB scans entry on every run would cost more than a backend re-run: a file
        # whose stat is as it was when its checksum last matched is not hashed again (a write,
        # truncation or replacement changes mtime or ctime); `cache verify` always hashes.
        full = self.verify_checksums and not _unchanged_since_verified(path)
        problem = self._problem(path, full=full)
        if problem:
            self._discard(path)
            return None
        if full:
            _remember_verified(path)
        manifest = json.loads((path / MANIFEST).read_text())
        with contextlib.suppress(OSError):
            os.utime(path)  # last use, for `cache gc --older-than`
        return CacheEntry(stage, key, path, manifest)

    def contains(self, stage: str, key: str) -> bool:
        """A cheap look (manifest and sizes); `lookup` verifies checksums before an entry is read."""
        path = self.entry_path(stage, key)
        return path.is_dir() and self._problem(path, full=False) is None

    def verify(self, entry_path: Path) -> str | None:
        """None when the entry is intact, else what is wrong with it."""
        return self._problem(entry_path, full=True)

    @staticmethod
    def _problem(path: Path, full: bool) -> str | None:
        try:
            manifest = json.loads((path / MANIFEST).read_text())
            files = manifest["files"]
        except (OSError, ValueError, KeyError, TypeError):
            return "missing or unreadable manifest"
        for name, info in files.items():
            item = path / name
            if not item.is_file():
                return f"{name} is missing"
            if item.stat().st_size != info["bytes"]:
                return f"{name} has {item.stat().st_size} bytes, the manifest says {info['bytes']}"
            if full and file_sha256(item) != info["sha256"]:
                return f"{name} does not match its checksum"
        return None

    def _discard(self, path: Path) -> None:
        aside = path.with_name(f"{_TMP_PREFIX}corrupt-{path.name}-{uuid.uuid4().hex[:8]}")
        with contextlib.suppress(OSError):
            os.rename(path, aside)
            shutil.rmtree(aside, ignore_errors=True)

    @contextlib.contextmanager
    def lock(self, stage: str, key: str) -> Iterator[None]:
        """Exclusive lock on one key across processes; a second run waits, then finds the entry."""
        folder = self.root / stage
        try:
            folder.mkdir(parents=True, exist_ok=True)
            handle = open(folder / f"{key}.lock", "a+")
        except OSError as exc:
            raise CacheError(f"{folder}: cannot write the cache ({exc.strerror})") from None
        with handle:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(handle.fileno(), fcntl.LOCK_UN)

    @contextlib.contextmanager
    def writer(self, stage: str, key: str, schema: TableSchema) -> Iterator[EntryWriter]:
        """A temporary entry; removed whole if the body raises, so no partial entry survives."""
        tmp = self.root / stage / f"{_TMP_PREFIX}{key}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        try:
            tmp.mkdir(parents=True)
        except OSError as exc:
            raise CacheError(f"{tmp.parent}: cannot write the cache ({exc.strerror})") from None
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

    def entries(self) -> Iterator[tuple[str, str, Path]]:
        if not self.root.is_dir():
            return
        for stage_dir in sorted(p for p in self.root.iterdir() if p.is_dir()):
            for entry in sorted(p for p in stage_dir.iterdir() if p.is_dir() and not p.name.startswith(_TMP_PREFIX)):
                yield stage_dir.name, entry.name, entry

    def leftovers(self) -> Iterator[Path]:
        """Temporary folders of runs that died before committing."""
        if not self.root.is_dir():
            return
        for stage_dir in self.root.iterdir():
            if stage_dir.is_dir():
                yield from (p for p in stage_dir.iterdir() if p.is_dir() and p.name.startswith(_TMP_PREFIX))

    def gc(self, older_than_days: float | None = None, dry_run: bool = False, checksums: bool = True) -> list[Path]:
        """Remove leftovers of dead runs, damaged entries, and entries unused for the given days."""
        removed: list[Path] = []
        cutoff = time.time() - older_than_days * 86400 if older_than_days is not None else None
        for path in self.leftovers():
            if not _owner_alive(path):  # a live writer's folder is work in progress
                removed.append(path)
        for _, _, path in self.entries():
            if self._problem(path, full=checksums) or (cutoff is not None and path.stat().st_mtime < cutoff):
                removed.append(path)
        if not dry_run:
            for path in removed:
                shutil.rmtree(path, ignore_errors=True)
        return removed


def _signatures(path: Path) -> dict[str, list[int]]:
    files = json.loads((path / MANIFEST).read_text())["files"]
    stats = {name: (path / name).stat() for name in [MANIFEST, *files]}
    return {name: [st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino] for name, st in stats.items()}


def _unchanged_since_verified(path: Path) -> bool:
    try:
        return json.loads((path / VERIFIED).read_text()) == _signatures(path)
    except (OSError, ValueError, KeyError, TypeError):
        return False


def _remember_verified(path: Path) -> None:
    """Best effort: a read-only cache is simply hashed again next time."""
    tmp = path / f"{_TMP_PREFIX}{VERIFIED}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        tmp.write_text(json.dumps(_signatures(path)))
        os.replace(tmp, path / VERIFIED)
    except (OSError, ValueError, KeyError, TypeError):
        with contextlib.suppress(OSError):
            tmp.unlink()


def _owner_alive(tmp: Path) -> bool:
    """Temporary folders carry their writer's pid; a folder whose writer is gone is a leftover."""
    try:
        pid = int(tmp.name.rsplit("-", 2)[-2])
    except (ValueError, IndexError):
        return False
    return pid_alive(pid)


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True  # someone else's process, or a number that is no pid: leave its files alone
    return True
