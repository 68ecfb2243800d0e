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

That was one row on one pair of kernels. A fresh AMD EPYC (Zen 4, AVX-512) machine with
numpy 2.4.6 (and with 2.3.5: the same figures; with numpy's AVX-512 and OpenBLAS's
own kernels switched off: the same again) later moved three HCE rows by more:
trial 0 cost 1.1e-6 relative, trial 3 cost 1.4e-4 and its final error 4.0e-5 m
(3 %), while dual, cautious and TNA stayed within 5e-12. A closed loop with a float32
wire amplifies a last-bit difference whenever it flips one float32 rounding, and
HCE's certainty-equivalent law (the raw estimate ĝ in the denominator of (14))
amplifies most: moving the controller's initial x by 1e-12 m moves the 60-s costs of
trials 0 and 3 by 3e-8 to 2.2e-6 in every mode, by 1e-11 m up to 3.8e-5 (cautious).
So a closed-loop trial's cost and final error are compared within CLOSED_LOOP_RTOL
and CLOSED_LOOP_ATOL_M: 7x and 2.5x the largest differences seen across machines.
What that still catches: a structural change, not a parameter's 1 %: Q2 1 % larger
moves the same costs by 3e-5 to 5e-4, R_eps 1 % by 2e-5 to 1.8e-4, k_d = 0.01 by
2e-5 to 7e-4 (trials 0 and 3, each mode). The sharp guards are the bit-for-bit ones
on one machine (sim == lockstep run == replay; the same campaign twice).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

#: relative tolerance of a pinned float64 result of an open computation (a peak torque)
PIN_RTOL = 1e-6
#: relative tolerance of a closed-loop trial's cost, and absolute of its final error [m]
CLOSED_LOOP_RTOL = 1e-3
CLOSED_LOOP_ATOL_M = 1e-4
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
