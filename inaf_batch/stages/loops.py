"""loops: Scan Context loop candidates of every scan among the older ones, each under the
distance cap verified by ICP seeded with Scan Context's yaw and the odometry's position, and
refused when it lands further from the odometry's guess than the drift since could explain. The table keeps every candidate and
its verdict; the backend stage picks from it with its own threshold, so a new threshold re-runs
only the backend."""

from __future__ import annotations

import os
import tempfile
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa

from inaf_batch.backend.edges import DriftGate
from inaf_batch.engine.dag import Stage, StageContext
from inaf_batch.io.prefetch import prefetch
from inaf_batch.engine.schemas import load_schema
from inaf_batch.stages.deskewed_scans import iter_deskewed_points
from inaf_batch.engine.tables import fixed_column, poses_column

if TYPE_CHECKING:
    from inaf_batch.backend.verify import Verification


@dataclass(frozen=True)
class LoopsConfig:
    rings: int = 20
    sectors: int = 60
    max_radius: float = 80.0
    exclude_recent: int = 50  # frames: the most recent are never candidates
    candidates: int = 10  # ring-key neighbours re-ranked by the column-shift distance
    tree_every: int = 10  # frames between rebuilds of the ring-key tree
    verify_below: float = 0.4  # candidates closer than this are verified by ICP (the backend's threshold is lower)
    verify_voxel: float = 1.0
    min_fitness: float = 0.4
    max_rmse: float = 0.3
    kept_voxel: float = 1.0  # scans kept for verification, downsampled (about 100 kB a scan)
    max_disagreement: float = 3.0  # m: a verified loop further than this (plus drift_share of the path between the two scans) from the odometry's guess is refused
    drift_share: float = 0.02  # of the path driven between match and query: the odometry drift a loop may correct
    max_separation: float = 10.0  # m: a candidate the odometry puts further apart than this plus the drift allowance is not verified


class SpilledScans:
    """Thinned scans kept in an unlinked temporary file instead of memory, so that the stage's
    memory stays flat however long the drive (about 200 kB a scan: 0.9 GB for 4,541 scans)."""

    def __init__(self) -> None:
        self._file = tempfile.TemporaryFile()
        self._spans: list[tuple[int, int]] = []
        self._end = 0

    def append(self, points: np.ndarray) -> None:
        data = np.ascontiguousarray(points, dtype=np.float32).tobytes()
        os.pwrite(self._file.fileno(), data, self._end)
        self._spans.append((self._end, len(points)))
        self._end += len(data)

    def __getitem__(self, index: int) -> np.ndarray:
        offset, count = self._spans[index]
        return np.frombuffer(os.pread(self._file.fileno(), 12 * count, offset), dtype=np.float32).reshape(count, 3)

    def close(self) -> None:
        self._file.close()


def compute(ctx: StageContext) -> None:
    from inaf_batch.backend.scan_context import ScanContextConfig, ScanContextDatabase
    from inaf_batch.backend.verify import VerifyConfig

    c: LoopsConfig = ctx.config
    database = ScanContextDatabase(ScanContextConfig(rings=c.rings, sectors=c.sectors, max_radius=c.max_radius,
                                                     exclude_recent=c.exclude_recent, candidates=c.candidates, tree_every=c.tree_every),
                                   capacity=ctx.inputs["ingest"].rows)
    check = VerifyConfig(voxel_size=c.verify_voxel, min_fitness=c.min_fitness, max_rmse=c.max_rmse)
    odometry = poses_column(ctx.inputs["odometry"].read_table(columns=["pose"]), "pose")
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(odometry[:, :3, 3], axis=0), axis=1))])
    kept = SpilledScans()
    try:
        rows = _candidates(ctx, database, check, odometry, travelled, kept)
    finally:
        kept.close()
    ctx.output.write_table(_table(rows))
    ctx.output.meta.update({"candidates": len(rows), "verified": sum(r["verified"] for r in rows)})


def _candidates(ctx: StageContext, database, check, odometry: np.ndarray, travelled: np.ndarray, kept: SpilledScans) -> list[dict]:
    from inaf_batch.registration.voxel_map import voxel_down_sample

    c: LoopsConfig = ctx.config
    gate = DriftGate(c.max_disagreement, c.drift_share, c.max_separation)
    scans = ctx.inputs["ingest"]
    rows: list[dict] = []
    # The verifications (an ICP from up to two seeds each) run in turn on one worker thread while
    # the next scans are described: on a drive with many revisits they would otherwise hold up the
    # scan loop (simulated KITTI 00: two thirds of the stage). The same calls on the same scans,
    # so the same verdicts; a queued one holds two indices, not scans.
    verifier = ThreadPoolExecutor(max_workers=1, thread_name_prefix="loop-verify")
    verifying: list[tuple[dict, Future, np.ndarray, float]] = []
    try:
        for index, (_, _, points, _) in enumerate(ctx.progress(prefetch(iter_deskewed_points(scans, odometry), depth=2), scans.rows, "loops")):
            kept.append(voxel_down_sample(np.asarray(points[:, :3], dtype=np.float64), 0.5 * c.kept_voxel))
            candidate = database.add(index, points)
            if candidate is None:
                continue
            row = {"query": index, "match": int(candidate.match), "distance": float(candidate.distance), "yaw": float(candidate.yaw),
                   "fitness": None, "rmse": None, "verified": False, "reason": f"distance over {c.verify_below}", "relative": None}
            guess = np.linalg.inv(odometry[candidate.match]) @ odometry[index]
            between = travelled[index] - travelled[candidate.match]
            apart = float(np.linalg.norm(guess[:3, 3]))
            if candidate.distance < c.verify_below and gate.too_far_to_verify(apart, between):
                # a place look-alike the odometry cannot have drifted onto: not worth an ICP (on simulated
                # KITTI 06 this skips 556 of 637 verifications and loses no loop)
                row["reason"] = f"odometry puts them {apart:.0f} m apart (allowed {gate.allowed(between) + c.max_separation:.0f} m)"
            elif candidate.distance < c.verify_below:
                # Scan Context gives the match sensor's yaw relative to the query: the query sits at -yaw in the
                # match's frame; where it sits, the odometry says, give or take its drift (what the loop corrects)
                job = verifier.submit(_verify, kept, index, row["match"], -candidate.yaw, guess[:3, 3], check)
                verifying.append((row, job, guess[:3, 3], gate.allowed(between)))
            rows.append(row)
        for row, job, at, allowed in verifying:
            _record(row, job.result(), at, allowed)
    finally:
        verifier.shutdown(wait=True, cancel_futures=True)  # a stopped run waits for one ICP at most
    return rows


def _verify(kept: SpilledScans, query: int, match: int, yaw: float, at: np.ndarray, check) -> Verification:
    from inaf_batch.backend.verify import verify_from_seeds

    return verify_from_seeds(kept[query], kept[match], yaw, at, check)


def _record(row: dict, result: Verification, at: np.ndarray, allowed: float) -> None:
    """The verification's verdict in the candidate's row: refused as well when it lands further
    from the odometry's guess ``at`` than ``allowed``."""
    off = float(np.linalg.norm(result.relative[:3, 3] - at))
    reason = result.reason or (f"{off:.1f} m from the odometry's guess (allowed {allowed:.1f} m)" if off > allowed else "")
    row.update(fitness=result.fitness, rmse=result.rmse, verified=not reason, reason=reason, relative=result.relative.reshape(-1))


def _table(rows: list[dict]) -> pa.Table:
    relative = np.stack([r["relative"] if r["relative"] is not None else np.full(16, np.nan) for r in rows]) if rows else np.zeros((0, 16))
    return pa.table(
        {
            "query": pa.array([r["query"] for r in rows], type=pa.int32()),
            "match": pa.array([r["match"] for r in rows], type=pa.int32()),
            "distance": pa.array([r["distance"] for r in rows], type=pa.float64()),
            "yaw": pa.array([r["yaw"] for r in rows], type=pa.float64()),
            "fitness": pa.array([r["fitness"] for r in rows], type=pa.float64()),
            "rmse": pa.array([r["rmse"] for r in rows], type=pa.float64()),
            "verified": pa.array([r["verified"] for r in rows], type=pa.bool_()),
            "reason": pa.array([r["reason"] for r in rows], type=pa.string()),
            "relative": fixed_column(relative, 16, nulls=np.array([r["relative"] is None for r in rows], dtype=bool)),
        },
        schema=load_schema("loops").arrow,
    )


STAGE = Stage(
    name="loops",
    version=5,
    inputs=("ingest", "odometry"),
    config_type=LoopsConfig,
    schema="loops",
    compute=compute,
    doc="Scan Context loop candidates, verified by ICP seeded with their yaw",
)
