"""The text output of ``dualcan replay``."""

from __future__ import annotations

import numpy as np


def fmt_torque(x: float) -> str:
    """A float32 torque, shortest form that reads back as the same float32."""
    return str(np.float32(x))
