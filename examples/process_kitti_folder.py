"""Process a KITTI odometry folder from Python and print the metrics.

    .venv/bin/python examples/process_kitti_folder.py [KITTI_ROOT] [SEQUENCE]

Without arguments it runs on the real KITTI sample shipped in tests/data.
"""

from __future__ import annotations

import sys
from pathlib import Path

import inaf_batch

root = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).parent.parent / "tests/data/kitti_real_00_f01-10"
sequence = sys.argv[2] if len(sys.argv) > 2 else "00"

result = inaf_batch.run(root, sequence=sequence, pipeline="icp", out=f"out/example-{sequence}")
for record in result.records:
    print(f"{record.name:<9} {'cached' if record.cached else 'computed':<8} {record.rows:>5} rows {record.seconds:6.2f} s")
metrics = result.metrics
if metrics:
    print(f"ATE {metrics['ate_rmse_m']:.3f} m, RPE {metrics['rpe_trans_m']:.3f} m / {metrics['rpe_rot_deg']:.3f} deg, t_err {metrics['t_err_pct']}")
print(f"outputs in {result.out}/")
