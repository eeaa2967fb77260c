"""The shipped default checkpoints, one per learned pipeline (see MODEL_CARD.md)."""

from __future__ import annotations

import hashlib
import json
from functools import lru_cache
from pathlib import Path
from typing import Any

from inaf_batch.errors import ConfigError

WEIGHTS_DIR = Path(__file__).resolve().parent
# Each shipped checkpoint's SHA-256 and encoder digest, so that planning a run keys the learned
# stages without importing torch (2 s) to load them; tests/test_weights.py holds it to the files.
DIGESTS_FILE = WEIGHTS_DIR / "digests.json"


def shipped() -> list[str]:
    return sorted(p.stem for p in WEIGHTS_DIR.glob("*.pt"))


def resolve(name_or_path: str) -> Path:
    """A shipped checkpoint by name (``direct``) or a checkpoint file by path."""
    candidate = Path(name_or_path)
    if candidate.suffix == ".pt" or candidate.is_file():
        if not candidate.is_file():
            raise ConfigError(candidate, "no such checkpoint file")
        return candidate
    path = WEIGHTS_DIR / f"{name_or_path}.pt"
    if not path.is_file():
        raise ConfigError(f"weights '{name_or_path}'", f"no shipped checkpoint of that name (shipped: {', '.join(shipped()) or 'none'}); "
                                                       "train one with `inaf-batch train` and pass its path")
    return path


def file_sha256(path: Path) -> str:
    """The SHA-256 of a checkpoint file's bytes (what a loaded checkpoint's ``sha256`` says)."""
    path = path.resolve()
    return _file_sha256(path, path.stat().st_mtime_ns)


@lru_cache(maxsize=16)
def _file_sha256(path: Path, mtime_ns: int) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def shipped_digests(path: Path) -> dict[str, Any] | None:
    """``{"sha256": ..., "encoder_digest": ... or None}`` when ``path`` holds a shipped checkpoint's
    bytes (wherever it lies), else None: an unknown file is loaded, and checked, to be keyed."""
    sha256 = file_sha256(path)
    return next((d for d in _digests().values() if d["sha256"] == sha256), None)


@lru_cache(maxsize=1)
def _digests() -> dict[str, dict[str, Any]]:
    return json.loads(DIGESTS_FILE.read_text()) if DIGESTS_FILE.is_file() else {}


def computed_digests() -> dict[str, dict[str, Any]]:
    """What ``digests.json`` must hold: each shipped checkpoint loaded (torch) and digested."""
    from inaf_batch.nn.bundle import load_learned

    models = {name: load_learned(WEIGHTS_DIR / f"{name}.pt") for name in shipped()}
    return {f"{name}.pt": {"sha256": m.sha256, "encoder_digest": m.encoder_digest} for name, m in models.items()}
