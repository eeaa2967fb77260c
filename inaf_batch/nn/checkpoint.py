"""Checkpoints: named state dicts plus JSON config and metadata, in one torch file.

Loading uses ``torch.load(..., weights_only=True)`` only, which refuses pickles that would import
and call arbitrary code, so opening a checkpoint from elsewhere cannot run anything. Config and
metadata are JSON strings inside the file for the same reason (no custom classes to unpickle).
Writes are atomic (temporary file in the same folder, fsync, rename): a crash leaves the old
checkpoint or the new one, never a torn file.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from inaf_batch.errors import InputError
from inaf_batch.io.atomic import write_bytes

__all__ = ["FORMAT", "VERSION", "Checkpoint", "file_sha256", "load_checkpoint", "save_checkpoint"]

FORMAT = "inaf-batch-checkpoint"
VERSION = 1


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint; ``sha256`` is the digest of the exact bytes that were loaded."""

    config: dict[str, Any]
    meta: dict[str, Any]
    states: dict[str, dict[str, Tensor]]
    sha256: str

    def restore(self, modules: Mapping[str, nn.Module]) -> None:
        """Load each named state into its module (strict: names and keys must match)."""
        missing = sorted(set(modules) - set(self.states))
        if missing:
            raise KeyError(f"checkpoint has no state for {', '.join(missing)}")
        for name, module in modules.items():
            module.load_state_dict(self.states[name], strict=True)


def file_sha256(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_checkpoint(path: str | os.PathLike[str], modules: Mapping[str, nn.Module], config: Mapping[str, Any],
                    meta: Mapping[str, Any]) -> str:
    """Write ``modules``' state dicts (on CPU), ``config`` and ``meta`` atomically; returns the
    file's SHA-256. ``config`` and ``meta`` must be JSON-serialisable (ValueError otherwise)."""
    path = Path(path)
    try:
        config_json = json.dumps(dict(config), sort_keys=True, allow_nan=False)
        meta_json = json.dumps(dict(meta), sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ValueError(f"checkpoint config/meta is not JSON-safe: {e}") from None
    state = {name: {k: v.detach().cpu() for k, v in m.state_dict().items()} for name, m in modules.items()}
    obj = {"format": FORMAT, "version": VERSION, "config_json": config_json, "meta_json": meta_json, "state": state}
    buf = io.BytesIO()
    torch.save(obj, buf)
    data = buf.getvalue()

    write_bytes(path, data, durable=True)
    return hashlib.sha256(data).hexdigest()


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    line = text[0].strip() if text else type(e).__name__
    return line if len(line) <= 160 else line[:157] + "..."


def load_checkpoint(path: str | os.PathLike[str]) -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint`, safely (weights_only, on CPU).

    Any problem (missing or unreadable file, not a torch file, a pickle that weights_only
    refuses, wrong format tag or version, malformed content) raises :class:`InputError`.
    """
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise InputError(path, "no such checkpoint file") from None
    except OSError as e:
        raise InputError(path, f"cannot read checkpoint: {e.strerror or e}") from None
    try:
        obj = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - every failure of an untrusted file is an input problem
        raise InputError(path, f"not a loadable checkpoint ({type(e).__name__}: {_first_line(e)})") from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise InputError(path, f"not an {FORMAT} file")
    if obj.get("version") != VERSION:
        raise InputError(path, f"unsupported checkpoint version {obj.get('version')!r} (expected {VERSION})")
    try:
        config, meta = json.loads(obj["config_json"]), json.loads(obj["meta_json"])
        states = obj["state"]
        ok = isinstance(config, dict) and isinstance(meta, dict) and isinstance(states, dict) and all(
            isinstance(n, str) and isinstance(s, dict) and all(isinstance(k, str) and isinstance(v, Tensor)
                                                              for k, v in s.items())
            for n, s in states.items()
        )
    except (KeyError, TypeError, ValueError):
        ok = False
    if not ok:
        raise InputError(path, "malformed checkpoint content")
    return Checkpoint(config=config, meta=meta, states={n: dict(s) for n, s in states.items()},
                      sha256=hashlib.sha256(data).hexdigest())
