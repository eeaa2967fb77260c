"""`inaf-batch demo`: the product in one command on a drive it makes itself."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from inaf_batch import api
from inaf_batch.simulate import simulate

DEMO_TRAJECTORY = "loop"  # comes back to its start: the drive a loop closure needs



def run_demo(
    out: Path,
    *,
    frames: int = 300,
    seed: int = 0,
    cache_dir: Path | None = None,
    progress: Any = None,
    on_stage: Any = None,
    echo: Callable[[str], None] = print,
) -> api.RunResult:
    """Simulate the demo drive as MCAP under out/drive, run the pipeline into out/run."""
    drive = simulate(DEMO_TRAJECTORY, Path(out) / "drive", frames=f"0:{frames}", fmt="mcap", seed=seed, overwrite=True, progress=progress)
    echo(f"simulated {drive.frames} scans of a {DEMO_TRAJECTORY} drive in {drive.seconds:.1f} s -> {drive.path}")
    return api.run(
        drive.input_path,
        out=Path(out) / "run",
        cache_dir=cache_dir,
        progress=progress or api.dag.no_progress,
        on_stage=on_stage,
    )
