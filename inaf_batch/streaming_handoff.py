"""Computing a stage and the stage that reads it at the same time.

When ingest and icp_qe both have to be computed, icp_qe need not wait for every scan to be encoded,
compressed and committed: ingest runs on a thread and hands each row group to icp_qe as it writes
it, through a bounded queue (memory stays flat). Both entries are committed as in a sequential run
and hold the same bytes; only the wall time changes."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import pyarrow as pa

_END = object()


class StreamedInput:
    """The upstream table while it is being written; offers what a stage reads of a CacheEntry."""

    def __init__(self, stage: str, rows: int, depth: int = 2) -> None:
        self.stage = stage
        self.rows = rows  # the rows the upstream stage will write (for progress bars)
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._closed = threading.Event()
        # Seconds each side spent blocked on the other, so that each stage's manifest gives its own
        # compute time: the writer waiting for the reader to take a row group, the reader waiting
        # for the next one. Each is written by one thread only.
        self.writer_waited_s = 0.0
        self.reader_waited_s = 0.0

    @property
    def meta(self) -> dict[str, Any]:
        raise RuntimeError(f"the {self.stage} entry's meta is not known until it is committed")

    def publish(self, table: pa.Table) -> None:
        """Called by the upstream writer for each row group; blocks while the reader is behind."""
        self._put(table)

    def finish(self, error: BaseException | None = None) -> None:
        self._put(_END if error is None else error)

    def _put(self, item: object) -> None:
        started = time.perf_counter()
        try:
            while not self._closed.is_set():  # a closed stream drops what comes: no reader is left
                try:
                    self._queue.put(item, timeout=0.1)
                    return
                except queue.Full:
                    continue
        finally:
            self.writer_waited_s += time.perf_counter() - started

    def close(self) -> None:
        """The reader is gone: stop blocking the writer, which still commits its entry."""
        self._closed.set()

    def iter_batches(self, columns: list[str] | None = None, batch_size: int = 8) -> Iterator[pa.RecordBatch]:
        while True:
            started = time.perf_counter()
            item = self._queue.get()
            self.reader_waited_s += time.perf_counter() - started
            if item is _END:
                return
            if isinstance(item, BaseException):
                raise item
            table = item if columns is None else item.select(columns)
            yield from table.to_batches(max_chunksize=batch_size)


def run_upstream(compute: Any, streamed: StreamedInput) -> tuple[Future, ThreadPoolExecutor]:
    """Start `compute()` (which returns the committed entry) on a thread feeding `streamed`."""
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="upstream-stage")

    def body() -> Any:
        try:
            entry = compute()
        except BaseException as exc:
            streamed.finish(exc)
            raise
        streamed.finish()
        return entry

    return pool.submit(body), pool


def join_upstream(future: Future, pool: ThreadPoolExecutor, streamed: StreamedInput, downstream_failed: bool) -> Any:
    if downstream_failed:
        streamed.close()
    try:
        return future.result()
    finally:
        pool.shutdown(wait=True)

