"""Digests of the code that computes a stage, for its cache key.

A stage's entry depends on its own module and on every project module it imports, at any depth
(the algorithm modules it calls, their helpers, defaults hidden in their dataclasses). The import
graph is read from the source with ``ast``, not by importing, so a module imported inside a
function counts as well. The engine (this module, the runner, the cache, config parsing, error
types) is left out: it moves data, it does not compute it, and a change there must not throw
every cached entry away.

Each file is hashed by its tokens without comments or blank lines, so re-indenting a comment or
fixing its wording keeps the cache; any change to code, a literal or a docstring does not.

Tokenising and parsing the project's files takes a few tenths of a second, as long as a short
drive's stages; :func:`remembered_in` keeps each file's digest and imports in a file beside the
cache, under the digest of the file's bytes, so that a run reads them back instead.
"""

from __future__ import annotations

import ast
import contextlib
import hashlib
import io
import json
import tokenize
from functools import lru_cache
from pathlib import Path
from typing import Callable, Iterator

from inaf_batch.io import atomic

PACKAGE = "inaf_batch"
PACKAGE_DIR = Path(__file__).resolve().parents[1]

# Left out of every stage's code digest: the engine's plumbing (what plans, keys, stores and
# streams entries), the read-ahead, the error types, and the modules that hold the stage registry
# or drive a run (importing one stage must not tie it to all the others). They move data rather
# than compute it. The engine's table readers are not among them: what they read goes into entries.
ENGINE_MODULES = frozenset(
    f"{PACKAGE}.{name}"
    for name in ("engine", "engine.dag", "engine.cache", "engine.config", "engine.schemas", "engine.streaming_handoff",
                 "engine.code_digest", "io.prefetch", "errors", "api", "cli", "stages")
)


def module_file(module: str) -> Path | None:
    """The source file of a project module (``inaf_batch.a.b``), or None for anything else."""
    if module != PACKAGE and not module.startswith(PACKAGE + "."):
        return None
    relative = Path(*module.split(".")[1:])
    for candidate in (PACKAGE_DIR / relative.with_suffix(".py"), PACKAGE_DIR / relative / "__init__.py"):
        if relative.parts and candidate.is_file():
            return candidate
    return None


def _package_of(module: str, path: Path) -> str:
    return module if path.name == "__init__.py" else module.rpartition(".")[0]


def imported_modules(module: str) -> frozenset[str]:
    """The project modules that ``module``'s source imports anywhere in its body, with the
    packages whose ``__init__`` runs on the way (the top-level package's is only lazy names)."""
    path = module_file(module)
    if path is None:
        return frozenset()
    stat = path.stat()
    return _imports_of(module, path, stat.st_mtime_ns, stat.st_size)


# What earlier runs found, by "imports:MODULE:SHA" or "tokens:SHA" (SHA: the digest of the file's
# bytes), and whether this process added to it; see :func:`remembered_in`.
_MEMO: dict[str, object] = {}
_MEMO_CHANGED = False


@lru_cache(maxsize=None)
def _bytes_digest(path: Path, mtime_ns: int, size: int) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _memoised(key: str, compute: Callable[[], object]) -> object:
    global _MEMO_CHANGED
    if key not in _MEMO:
        _MEMO[key], _MEMO_CHANGED = compute(), True
    return _MEMO[key]


@contextlib.contextmanager
def remembered_in(memo_file: Path) -> Iterator[None]:
    """Within the block, digests and imports come from ``memo_file`` where it has them, and
    what was computed anew is written back (atomically; an unreadable memo is recomputed)."""
    global _MEMO_CHANGED
    with contextlib.suppress(OSError, ValueError):
        saved = json.loads(Path(memo_file).read_text())
        if isinstance(saved, dict):
            _MEMO.update({k: v for k, v in saved.items() if k not in _MEMO})
    try:
        yield
    finally:
        if _MEMO_CHANGED:
            _MEMO_CHANGED = False
            with contextlib.suppress(OSError):
                Path(memo_file).parent.mkdir(parents=True, exist_ok=True)
                atomic.write_text(memo_file, json.dumps(_MEMO, sort_keys=True))


@lru_cache(maxsize=None)
def _imports_of(module: str, path: Path, mtime_ns: int, size: int) -> frozenset[str]:
    """Parsed once per file version (every stage's plan walks the shared modules again), and
    remembered across runs by the file's bytes."""
    key = f"imports:{module}:{_bytes_digest(path, mtime_ns, size)}"
    return frozenset(_memoised(key, lambda: sorted(_parse_imports(module, path))))  # type: ignore[arg-type]


def _parse_imports(module: str, path: Path) -> frozenset[str]:
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = _package_of(module, path).split(".")
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)  # `from pkg import submodule`
    with_parents = set()
    for name in found:
        parts = name.split(".")
        with_parents.update(".".join(parts[:i]) for i in range(2, len(parts) + 1))
    return frozenset(name for name in with_parents if module_file(name) is not None)


def code_closure(roots: tuple[str, ...]) -> tuple[str, ...]:
    """Every project module the roots reach through their imports, the engine left out."""
    seen: set[str] = set()
    pending = [root for root in roots if root not in ENGINE_MODULES]
    while pending:
        module = pending.pop()
        if module in seen or module_file(module) is None:
            continue
        seen.add(module)
        pending.extend(m for m in imported_modules(module) if m not in seen and m not in ENGINE_MODULES)
    return tuple(sorted(seen))


@lru_cache(maxsize=None)
def _file_digest(path: Path, mtime_ns: int, size: int) -> str:
    return str(_memoised(f"tokens:{_bytes_digest(path, mtime_ns, size)}", lambda: _token_digest(path)))


def _token_digest(path: Path) -> str:
    digest = hashlib.sha256()
    skipped = {tokenize.COMMENT, tokenize.NL, tokenize.ENCODING}
    with io.open(path, "rb") as handle:
        for token in tokenize.tokenize(handle.readline):
            if token.type not in skipped:
                digest.update(f"{token.type}:{token.string}\x00".encode())
    return digest.hexdigest()


def file_digest(path: Path) -> str:
    stat = path.stat()
    return _file_digest(path, stat.st_mtime_ns, stat.st_size)


def code_digest(roots: tuple[str, ...]) -> str:
    """One digest over the closure of ``roots``: module names and their token digests."""
    digest = hashlib.sha256()
    for module in code_closure(roots):
        path = module_file(module)
        assert path is not None
        digest.update(f"{module}={file_digest(path)}\n".encode())
    return digest.hexdigest()
