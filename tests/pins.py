"""How a value pinned on one machine is compared on another (tests/golden/README.md).

Bit-identity is promised between computations on ONE machine (docs/architecture.md,
"What bit for bit promises"): ``dualcan sim``, a lockstep ``dualcan run`` and
``dualcan replay`` of its log, trial i of a campaign. A number written into the repo on
one machine and read back on another is a different thing: numpy and OpenBLAS choose
their SIMD kernels per CPU, and the last bits of float64 results differ between kernels.

Measured, on an AVX-512 Xeon emulating an AVX2-only CPU
(``NPY_DISABLE_CPU_FEATURES=X86_V4,AVX512_ICL,AVX512_SPR OPENBLAS_CORETYPE=Haswell
dualcan montecarlo --trials 6 --seconds 60 --no-plots``): one of the 24 rows changed,
trial 0 HCE, its cost by 4.3e-9 relative (59.422673793447004 -> 59.422673538896525, the
very figure a fresh AMD EPYC machine gave) and its final error by 2.4e-9 m; the torques
(float32) and every other row were unchanged, and so was every frame of a 20-s lockstep
run (the float32 wire rounds the float64 difference away). The tolerances below are
~200x those differences, wide enough for any CPU's kernels, and still far below what a
change of behaviour does to a pinned number: the same 60-s HCE trial with Q2 0.1 %
larger moves its cost by 2.4e-4 relative, k_d = 0.001 by 1.2e-4, a noise σ_ε 0.1 %
larger by 4.6e-5 (50-240x PIN_RTOL).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

#: relative tolerance of a pinned float64 result (a cost, a peak torque)
PIN_RTOL = 1e-6
#: absolute tolerance of a pinned small float64 distance [m] (a final pose error)
PIN_ATOL_M = 5e-7
#: relative tolerance of a float32 wire value: ~170 float32 steps, for the closed loop's
#: spreading of one flipped rounding over the frames that follow it
WIRE_RTOL = 1e-5
#: absolute floor of a float32 wire value near zero (N·m, turns, turns/s, m, rad)
WIRE_ATOL = 1e-6
#: an encoder position may land one count the other side of a boundary [turns]
ENCODER_COUNT_TURNS = 1.0 / 8192


def close_to_pin(got: float, want: float, rtol: float = PIN_RTOL, atol: float = 0.0) -> bool:
    """``got`` (this machine) agrees with ``want`` (pinned on some machine)."""
    if math.isnan(want):
        return math.isnan(got)
    return math.isclose(got, want, rel_tol=rtol, abs_tol=atol)


def wire_tolerance(signal_name: str, is_float: bool, scale: float) -> tuple[float, float]:
    """(rtol, atol) for one decoded DBC signal: integers exact; a scaled integer one
    least significant bit; a float32 ``WIRE_RTOL`` (a position also one encoder count)."""
    if not is_float:
        return (0.0, 0.0) if scale == 1 else (0.0, abs(scale) * 1.000001)
    atol = ENCODER_COUNT_TURNS * 1.000001 if signal_name == "Pos_Estimate" else WIRE_ATOL
    return WIRE_RTOL, atol


def signals_close(got: Mapping[str, float], want: Mapping[str, float],
                  tolerances: Mapping[str, tuple[float, float]]) -> list[str]:  # fmt: skip
    """The names of the signals of one frame that differ beyond their tolerance."""
    if set(got) != set(want):
        return sorted(set(got) ^ set(want))
    bad = []
    for name, w in want.items():
        rtol, atol = tolerances[name]
        if not close_to_pin(float(got[name]), float(w), rtol, atol):
            bad.append(name)
    return bad
