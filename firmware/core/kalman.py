"""filterpy's ``KalmanFilter``, imported without the rest of filterpy.

``import filterpy.kalman`` runs filterpy's package ``__init__``, which imports every
subpackage: ``filterpy.stats`` (``scipy.stats``), ``filterpy.common`` and the other
filters of ``filterpy.kalman`` (``scipy.linalg``), ``filterpy.discrete_bayes``
(``scipy.ndimage``). About 0.9 s of a node's start-up, of which the estimator uses
one class, whose module (``filterpy/kalman/kalman_filter.py``) needs numpy, two
helpers of ``filterpy.common.helpers`` and ``filterpy.stats.logpdf`` (only for its
lazily computed ``log_likelihood`` and ``likelihood``).

So, unless some of filterpy is already imported (then it is used as it is), the
packages ``filterpy``, ``filterpy.common``, ``filterpy.stats`` and ``filterpy.kalman``
are placed in ``sys.modules`` as filterpy's own modules (their real specs, paths and
files) whose ``__init__`` has not run yet, and ``filterpy.kalman.kalman_filter`` is
imported from them. The first lookup of any other name in one of them runs its real
``__init__`` in place, so later users of filterpy (``import filterpy.kalman``,
``from filterpy.common import Q_discrete_white_noise``) get the whole package and
the same ``KalmanFilter`` class. ``logpdf`` until then is a function that imports
the real ``filterpy.stats`` (and scipy) on its first call.
"""

from __future__ import annotations

import importlib.util
import sys
import threading
from types import ModuleType
from typing import TYPE_CHECKING, Any

#: the subpackages kalman_filter.py imports from, placed before their __init__ runs
DEFERRED = ("common", "stats", "kalman")


def logpdf(*args: Any, **kwargs: Any) -> Any:
    """``filterpy.stats.logpdf``, imported on the first call (it needs scipy.stats)."""
    from filterpy.stats.stats import logpdf as real

    return real(*args, **kwargs)


def _deferred(name: str) -> ModuleType:
    """Package ``name`` as filterpy's own module, its ``__init__`` run on the first
    lookup of a name it does not hold yet."""
    spec = importlib.util.find_spec(name)  # the parent is in sys.modules: none is run
    assert spec is not None and spec.loader is not None, name
    mod = importlib.util.module_from_spec(spec)
    loader = spec.loader
    ran: list[bool] = []
    lock = threading.RLock()  # one thread runs the __init__, another waits for it

    def __getattr__(attr: str) -> Any:  # noqa: N807 - the module protocol (PEP 562)
        with lock:
            if not ran:
                ran.append(True)
                loader.exec_module(mod)  # the real __init__, in this module
        try:  # it has run (or is running, in this thread): the name is there or not
            return mod.__dict__[attr]
        except KeyError:
            raise AttributeError(f"module {name!r} has no attribute {attr!r}") from None

    mod.__getattr__ = __getattr__  # type: ignore[method-assign]
    sys.modules[name] = mod
    return mod


def _import_kalman_filter() -> Any:
    if "filterpy" in sys.modules:  # imported already (whole or in part): use it as is
        from filterpy.kalman import KalmanFilter as Imported

        return Imported
    top = _deferred("filterpy")
    for sub in DEFERRED:
        setattr(top, sub, _deferred(f"filterpy.{sub}"))
    # not `from filterpy.common import helpers`: `from` looks the name up in the
    # package first, which would run its __init__
    helpers = _submodule("filterpy.common.helpers")
    top.common.pretty_str = helpers.pretty_str
    top.common.reshape_z = helpers.reshape_z
    top.stats.logpdf = logpdf
    return _submodule("filterpy.kalman.kalman_filter").KalmanFilter


def _submodule(name: str) -> ModuleType:
    """Import ``name`` alone (``__import__`` without a from-list: the import
    statement's own path, so ``-X importtime`` shows it)."""
    __import__(name)
    return sys.modules[name]


if TYPE_CHECKING:
    from filterpy.kalman import KalmanFilter
else:
    KalmanFilter = _import_kalman_filter()

__all__ = ["KalmanFilter"]
