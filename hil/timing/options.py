"""What ``dualcan jitter`` runs: its options, as the command line gives them."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class JitterOptions:
    """What ``dualcan jitter`` runs. ``interface=None``: the embedded default bus."""

    period: float = 0.05
    seconds: float = 60.0
    mode: str = "dual"
    seed: int = 0
    scenario: str = "paper"
    interface: str | None = None
    channel: str | None = None
    out: str | None = None
    faults: str | None = None
    config: str | None = None  #: TOML run configuration (as dualcan run)
    torque_limit: float | None = None  #: the controller's --torque-limit [N·m]
    hardware: str | None = None  #: both nodes' --hardware profile (None: the packaged one)
    spin_margin: float | None = None  #: None: the controller's default (200 µs)
    gc: str | None = None  #: freeze | disable | off (None: the default, freeze)
    affinity: tuple[int, ...] | None = None
    fifo: int | None = None  #: SCHED_FIFO priority for our loop (and cyclictest)
    inject_stall: str | None = None  #: "CYCLE:DURATION", the controller's test hook
    feedback: str | None = None  #: rtr | cyclic (None: [node] feedback, rtr)
    cyclictest: bool = True
    cyclictest_binary: str | None = None  #: None: find it (PATH, /usr/bin)
    cyclictest_cpu: int | None = None
    plot: bool = True
    progress: bool = False
    bitrate: int | None = None  #: the embedded relay's modelled wire [bit/s] (None: none)
    direct: bool = True  #: the embedded relay grants direct delivery (off: every frame relayed)
