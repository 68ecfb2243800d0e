"""filterpy's KalmanFilter without the rest of filterpy (firmware/core/kalman.py): the
firmware loads no scipy, the likelihoods still are filterpy's, and later users of
filterpy get the whole package and the same class. Each case in a fresh interpreter:
what is imported is the point."""

from __future__ import annotations

import subprocess
import sys

from support import ROOT, child_env

#: a controller built and stepped, then what was loaded: no scipy at all
STEPPED = """
import sys
import numpy as np
from firmware.core.config import ControllerConfig
from firmware.core.controller import Controller
c = Controller(ControllerConfig())
rng = np.random.default_rng(3)
for k in range(20):
    c.step(0.01 * k, 0.012 * k, *rng.normal(0.2, 0.01, 2))
assert c.estimator.kf.y.any()  # the Kalman updates ran
loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("scipy", "filterpy"))
assert not [m for m in loaded if m.startswith("scipy")], loaded
assert loaded == ["filterpy", "filterpy.common", "filterpy.common.helpers", "filterpy.kalman",
                  "filterpy.kalman.kalman_filter", "filterpy.stats"], loaded
"""

#: the likelihoods of an update, against scipy's own computation, then the whole package
LIKELIHOOD = """
import sys
import numpy as np
from firmware.core.config import EstimatorConfig
from firmware.core.estimator import WeightEstimator, initial_weights
est = WeightEstimator(4, EstimatorConfig(), initial_weights(4, EstimatorConfig(), 1))
est.update(np.linspace(0.1, 0.9, 4), 0.3, -0.2, 0.01, -0.02)
assert "scipy.stats" not in sys.modules
ll, lik = est.kf.log_likelihood, est.kf.likelihood
from scipy.stats import multivariate_normal
y, S = est.kf.y, est.kf.S
ref = multivariate_normal.logpdf(y.ravel(), np.zeros(2), S, allow_singular=True)
assert ll == ref and np.isfinite(ll) and lik == np.exp(ref), (ll, lik, ref)
import filterpy.kalman
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import *  # noqa
assert filterpy.kalman.KalmanFilter is type(est.kf)
assert UnscentedKalmanFilter.__module__ == "filterpy.kalman.UKF"
assert Q_discrete_white_noise(2, 0.1).shape == (2, 2)
import filterpy
assert filterpy.__version__ and filterpy.stats.mahalanobis  # its __init__ has run
assert filterpy.stats.logpdf is filterpy.stats.stats.logpdf
"""

#: filterpy imported first: the firmware uses it as it is
BEFORE = """
import filterpy.kalman
from firmware.core.estimator import KalmanFilter
assert KalmanFilter is filterpy.kalman.KalmanFilter
assert filterpy.stats.logpdf.__module__ == "filterpy.stats.stats"
"""


def _python(code: str) -> None:
    r = subprocess.run([sys.executable, "-c", code], env=child_env(), cwd=ROOT,
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]


def test_the_firmware_loads_no_scipy() -> None:
    _python(STEPPED)


def test_the_likelihoods_are_scipys_and_filterpy_stays_whole() -> None:
    _python(LIKELIHOOD)


def test_filterpy_imported_before_is_used_as_it_is() -> None:
    _python(BEFORE)
