"""Computing a stage and the stages that read it at the same time.

When ingest and its readers (icp_qe, range_image) have to be computed, they need not wait for every
scan to be encoded, compressed and committed: ingest runs on a thread and hands each row group to
each reader as it writes it, through one bounded queue per reader (memory stays flat); a reader
that streams in turn (range_image to dl_pe) does the same. Every entry is committed as in a
sequential run and holds the same bytes; only the wall time changes."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor, wait
from typing import Any

import pyarrow as pa

_END = object()


class StreamedInput:
    """The upstream table while it is being written; offers what a stage reads of a CacheEntry."""

    # One row group waiting per reader: ingest feeds two readers now, and a second one queued for each
    # raised the run's peak by about 60 MiB on 1,500 simulated frames, for no speed.
    def __init__(self, stage: str, rows: int, depth: int = 1) -> None:
        self.stage = stage
        self.rows = rows  # the rows the upstream stage will write (for progress bars)
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._closed = threading.Event()
        # Seconds each side spent blocked on the other, so that each stage's manifest gives its own
        # compute time: the writer waiting for the reader to take a row group, the reader waiting
        # for the next one. Each is written by one thread only.
        self.writer_waited_s = 0.0
        self.reader_waited_s = 0.0
        self._writer_meta: dict[str, Any] | None = None
        self._meta: dict[str, Any] | None = None
        self._started = threading.Event()

    def bind_meta(self, meta: dict[str, Any]) -> None:
        """The upstream writer's meta, read when its first row group is published."""
        self._writer_meta = meta

    @property
    def meta(self) -> dict[str, Any]:
        """The upstream's meta as it stood when it wrote its first rows: what a stage sets before
        writing (range_image's image shape), not what it adds at the end."""
        started = time.perf_counter()
        self._started.wait()
        self.reader_waited_s += time.perf_counter() - started
        if self._meta is None:
            raise RuntimeError(f"the {self.stage} entry's meta is not known until it is committed")
        return self._meta

    def publish(self, table: pa.Table) -> None:
        """Called by the upstream writer for each row group; blocks while the reader is behind."""
        self._start()
        self._put(table)

    def finish(self, error: BaseException | None = None) -> None:
        self._start()
        self._put(_END if error is None else error)

    def _start(self) -> None:
        if not self._started.is_set():
            self._meta = dict(self._writer_meta) if self._writer_meta else None  # none set before writing: not known yet
            self._started.set()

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

    def _get(self) -> object:
        """The next item; the end once the reader has closed the stream (a prefetch thread of a
        reader that stopped must not wait for rows nobody will take)."""
        while True:
            try:
                return self._queue.get(timeout=0.1)
            except queue.Empty:
                if self._closed.is_set():
                    return _END

    def iter_batches(self, columns: list[str] | None = None, batch_size: int = 8) -> Iterator[pa.RecordBatch]:
        while True:
            started = time.perf_counter()
            item = self._get()
            self.reader_waited_s += time.perf_counter() - started
            if item is _END:
                return
            if isinstance(item, BaseException):
                raise item
            table = item if columns is None else item.select(columns)
            yield from table.to_batches(max_chunksize=batch_size)


def compute_together(
    members: Sequence[str],
    upstream_of: Mapping[str, str],
    rows: int,
    compute: Callable[[str, dict[str, StreamedInput], Callable[[Any], None], Callable[[], float]], Any],
) -> dict[str, Any]:
    """Computes `members` at once, each on a thread of its own; the entries by name.

    A member named in `upstream_of` reads that member's row groups as they are written (one
    bounded queue per reader); the others read committed entries only. `compute(name, streamed,
    attach, waited)` runs one member: `streamed` its streamed input (if any), `attach(writer)`
    hands the member's writer to its readers, `waited()` the seconds it has spent blocked on a
    partner so far. A failed reader lets its upstream go on and commit; a failed upstream fails its
    readers with its own error. After every thread has ended, the first member's error (in
    `members` order, upstreams first) is raised."""
    inputs = {name: StreamedInput(upstream_of[name], rows) for name in members if name in upstream_of}
    outputs = {name: [inputs[r] for r in members if upstream_of.get(r) == name] for name in members}

    def body(name: str) -> Any:
        own_input, streams = inputs.get(name), outputs[name]

        def attach(writer: Any) -> None:
            if streams:
                writer.listener = lambda table: [stream.publish(table) for stream in streams]
                for stream in streams:
                    stream.bind_meta(writer.meta)

        def waited() -> float:
            return (own_input.reader_waited_s if own_input else 0.0) + sum(s.writer_waited_s for s in streams)

        streamed = {upstream_of[name]: own_input} if own_input is not None else {}
        try:
            entry = compute(name, streamed, attach, waited)
        except BaseException as exc:
            for stream in streams:
                stream.finish(exc)
            raise
        finally:
            if own_input is not None:
                own_input.close()  # its upstream no longer waits for it, whatever it read
        for stream in streams:
            stream.finish()
        return entry

    with ThreadPoolExecutor(max_workers=len(members), thread_name_prefix="stage") as pool:
        futures = {name: pool.submit(body, name) for name in members}
        wait(list(futures.values()))
    for future in futures.values():
        if future.exception() is not None:
            raise future.exception()
    return {name: future.result() for name, future in futures.items()}
