"""Orchestration: trials, launcher, Monte Carlo, timing analysis, reports, the CLI."""

import os

# One BLAS thread per process, set before numpy loads: the firmware is single-threaded
# by design, and with several node processes on two cores OpenBLAS's worker threads
# spin against each other (measured: filterpy's 100×100 update went from 0.13 ms to
# 14 ms per step with an emulator process beside it). Users may still override.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
