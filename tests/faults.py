"""Helpers of the fault tests (kill and resume, failing writes, safety): the console script in a
subprocess, a small real drive, and the outputs of a run with the wall-time fields taken out."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

from .conftest import copy_real_kitti

BIN = Path(sys.executable).parent / "inaf-batch"
ERROR = "inaf-batch: error: "
_STAGE_LINE = re.compile(r"^  \w+\s+(cached|computed)\s")


def command(*args: object) -> list[str]:
    base = [str(BIN)] if BIN.exists() else [sys.executable, "-m", "inaf_batch.cli"]
    return [*base, *map(str, args)]


def environment() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k not in ("INAF_DEBUG", "INAF_CACHE_DIR")}


def cli(*args: object, timeout: float = 300, **kwargs: Any) -> subprocess.CompletedProcess:
    return subprocess.run(command(*args), capture_output=True, text=True, timeout=timeout, env=environment(), **kwargs)


copy_drive = copy_real_kitti


def error_line(stderr: str) -> str:
    """The one error line of a failed run: the last line, the only one of its kind, and before it
    nothing but the stage lines a run prints as it goes (no traceback, no warning)."""
    lines = stderr.splitlines()
    assert lines and lines[-1].startswith(ERROR), stderr
    assert all(_STAGE_LINE.match(line) for line in lines[:-1]), stderr
    return lines[-1]


def outputs(out: Path) -> dict[str, bytes]:
    """Every file in `out` (hidden ones too) by name; in manifest.json, metrics.json and
    metrics.md the fields that hold wall times and memory (a stage's seconds, compute and wait
    seconds, peak resident set, frames/s) and whether a stage was cached are taken out: they
    differ between runs by nature, nothing else may."""
    found: dict[str, bytes] = {}
    for path in sorted(out.rglob("*")):
        if not path.is_file():
            continue
        name = str(path.relative_to(out))
        data = path.read_bytes()
        if name == "manifest.json":
            manifest = json.loads(data)
            for stage in manifest.get("stages", []):
                for measured in ("seconds", "compute_seconds", "wait_seconds", "peak_rss_mib", "cached"):
                    del stage[measured]
            for measured in ("fps", "wall_fps"):
                manifest.get("metrics", {}).pop(measured, None)
            manifest.pop("stages_wall_s", None)
            data = json.dumps(manifest, indent=2).encode()
        elif name == "metrics.json":
            metrics = json.loads(data)
            for measured in ("fps", "wall_fps", "cached_stages"):
                metrics.pop(measured, None)
            data = json.dumps(metrics, indent=2).encode()
        elif name == "metrics.md":
            data = b"\n".join(line for line in data.splitlines() if b"frames/s" not in line)
        found[name] = data
    return found


def tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}
