"""The HIL orchestration, in rooms.

Here, shared by every study: scenarios, the in-process trial, the run configuration,
node options, the launcher of the dry run (bus, node processes, supervision, outputs)
and its grid, health and plots; ``recording/`` (run.mcap, the live view). One package
per study: ``montecarlo/``, ``timing/``, ``faults/``, ``replay/``; they import the
shared rooms, never each other. ``cli/``: one thin module per ``dualcan`` subcommand.
"""

import os

# One BLAS thread per process, set before numpy loads: the firmware is single-threaded
# by design, and with several node processes on two cores OpenBLAS's worker threads
# spin against each other (measured: filterpy's 100×100 update went from 0.13 ms to
# 14 ms per step with an emulator process beside it). Users may still override.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
