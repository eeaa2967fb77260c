"""Files and folders written whole or not at all: each is written under a temporary name beside
its final one (the same filesystem, so the rename is atomic) and renamed into place when the
writing succeeded; what a failed or killed writer leaves is its temporary name, never half a file
under the final one.

The cache's entries are the one exception: they are folders swapped in through a folder handle
held open (``cache.py``), so that a run reads what it wrote even while another replaces it."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


def temporary_name(path: Path) -> Path:
    """``.STEM.tmp-PID.SUFFIX`` beside ``path``: the suffix kept for writers that go by it, the
    process id so that a later writer can tell a dead writer's leftovers from a live one's."""
    return path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], durable: bool = False) -> Iterator[Path]:
    """A temporary path to write instead of ``path``, renamed onto it when the block ends without
    error and removed otherwise. ``durable`` flushes the file and the rename to disk, for what
    must survive a power cut (checkpoints), at a few milliseconds a file."""
    final = Path(path)
    tmp = temporary_name(final)
    try:
        yield tmp
        if not tmp.exists():
            raise FileNotFoundError(f"nothing was written to the temporary file {tmp}")
        if durable:
            with open(tmp, "rb") as handle:
                os.fsync(handle.fileno())
        os.replace(tmp, final)
        if durable:
            _fsync_folder(final.parent)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def write_text(path: str | os.PathLike[str], text: str, durable: bool = False) -> None:
    with atomic_path(path, durable) as tmp:
        tmp.write_text(text)


def write_bytes(path: str | os.PathLike[str], data: bytes, durable: bool = False) -> None:
    with atomic_path(path, durable) as tmp:
        tmp.write_bytes(data)


def _fsync_folder(folder: Path) -> None:
    with contextlib.suppress(OSError):  # not possible on every platform or filesystem
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def staging_folder(parent: Path, name: str) -> Iterator[Path]:
    """A fresh temporary folder in ``parent``, removed with whatever is left in it."""
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", suffix=".partial", dir=parent))
    try:
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def staged_output(final: Path | str, overwrite: bool) -> Iterator[Path]:
    """A path to write instead of ``final`` (a file or a folder, not yet there, with the same name),
    renamed to ``final`` when the block succeeds (see :func:`commit_staged`)."""
    final = Path(final)
    if (final.exists() or final.is_symlink()) and not overwrite:
        raise FileExistsError(f"{final} exists (pass overwrite=True to replace it)")
    with staging_folder(final.parent, final.name) as tmp:
        staged = tmp / final.name
        yield staged
        commit_staged(staged, final, overwrite, tmp)


def commit_staged(staged: Path, final: Path, overwrite: bool, trash: Path) -> None:
    """``staged`` renamed to ``final``. An existing ``final`` is replaced only with ``overwrite``:
    a file by the rename itself, a folder first moved into ``trash`` (the staging folder)."""
    if final.exists() or final.is_symlink():
        if not overwrite:
            raise FileExistsError(f"{final} exists (pass overwrite=True to replace it)")
        if final.is_dir() and not final.is_symlink():
            os.replace(final, trash / f"old-{final.name}")
    os.replace(staged, final)
