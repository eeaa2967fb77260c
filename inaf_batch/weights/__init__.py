"""The shipped default checkpoints, one per learned pipeline (see MODEL_CARD.md)."""

from __future__ import annotations

from pathlib import Path

from inaf_batch.errors import ConfigError

WEIGHTS_DIR = Path(__file__).resolve().parent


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
