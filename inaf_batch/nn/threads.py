"""torch's intra-op threads for a block of work: one.

The pipeline's torch work is small tensors (one pair's gate and LSTM step, four image pairs a CNN
call) beside a busy ICP thread on the same cores. A second torch thread gains nothing there: each
of oneDNN's parallel regions waits for it (in single cold runs on 2 shared cores and 500
simulated frames, the fusion stage took 10.0 s instead of 6.0 s and dl_pe 17.9 s instead of 16.6
s; this machine's timings vary by some 20 % from run to run). One thread also makes
the results the same bits on any machine: reductions split across threads (the LSTM's backward,
a convolution's sums) change in the last bits with the thread count."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """torch on one intra-op thread inside the block, the caller's count restored after it. The
    count is global to the process: the pipeline's torch stages never run at the same time (fusion
    reads dl_pe), so none sees the other's setting change under it."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)
