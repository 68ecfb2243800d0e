"""hil.timing.e2e: estimates matched to the emulator's records, torque -> reflecting estimates."""

from __future__ import annotations

import numpy as np

from hil.timing import e2e


def test_estimates_matched_by_payload_and_reflecting_latency() -> None:
    # emulator sent, per side, payloads 10.. with applied counts; both sides interleaved
    est_side = np.array([0, 1, 0, 1, 0, 1, 0, 1])
    est_data = np.array([10, 20, 11, 21, 12, 22, 13, 23], np.uint64)
    est_applied = np.array([1, 1, 1, 1, 2, 2, 3, 3])
    # the firmware missed (dropped) payload 21 and saw a foreign estimate (99)
    rx_side = np.array([0, 1, 0, 0, 1, 1, 0, 1])
    rx_data = np.array([10, 20, 11, 12, 99, 22, 13, 23], np.uint64)
    applied = e2e.match_estimates(rx_side, rx_data, est_side, est_data, est_applied)
    assert applied.tolist() == [1, 1, 1, 2, -1, 2, 3, 3]
    rx_t = np.array([100, 101, 200, 300, 301, 302, 400, 401], np.int64)
    # torque pair 2 sent at 250, pair 3 at 350, pair 4 at 450 (never reflected)
    lat, found = e2e.reflecting_latency([250, 350, 450], [2, 3, 4], rx_side, rx_t, applied)
    assert found.tolist() == [True, True, False]
    assert lat[:2].tolist() == [302 - 250, 401 - 350]
