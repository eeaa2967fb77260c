"""Nightly regression over KITTI sequences with a baseline gate (`inaf-batch regress`).

    from inaf_batch.regression import RegressionRequest, make_executor, run_regression
    request = RegressionRequest(Path("kitti"), ("00", "01"), "icp", Path("out/nightly"), baseline=Path("baseline.json"))
    result = run_regression(request, make_executor("ray", address="head:6379"))
    print(result.exit_code, result.document["aggregate"]["t_err_pct"])

report.py is the pure part (comparison, aggregate, JSON and Markdown), executors.py runs the
sequence tasks (a process pool or Ray), plots.py draws, runner.py ties them together.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

# Lazy, so that a pool worker importing executors.py or tasks.py gets nothing heavy with them.
_EXPORTS = {
    "LocalExecutor": "executors", "RayExecutor": "executors", "make_executor": "executors",
    "GATED_METRICS": "report", "REPORTED_METRICS": "report", "Comparison": "report", "MetricDelta": "report",
    "Verdict": "report", "compare": "report", "judge": "report",
    "RegressionReport": "runner", "RegressionRequest": "runner", "parse_sequences": "runner", "run_regression": "runner",
    "SequenceOutcome": "tasks", "SequenceTask": "tasks", "run_sequence": "tasks",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(import_module(f"inaf_batch.regression.{_EXPORTS[name]}"), name)
    raise AttributeError(name)
