"""Frames lost upstream of a node are counted from the gaps in their stamps (#19.7)."""
from __future__ import annotations

import numpy as np

from plen_locate.common.diagnostics import StampGaps

PERIOD_NS = 100_000_000  # a plain 10 Hz publisher


def _lost(stamps, expected_period_ns=0.0, gaps=None):
    gaps = gaps or StampGaps()
    return [gaps.update(int(s), expected_period_ns) for s in stamps], gaps


def test_a_keep_last_queue_dropping_runs_of_frames_is_counted():
    rng = np.random.default_rng(7)
    sent = np.arange(33) * PERIOD_NS + rng.integers(-2_000_000, 2_000_000, 33)  # 2 ms jitter
    # a slow node behind a keep-last queue sees runs of consecutive frames with gaps between (13 of 33 lost)
    arrived = np.sort(rng.choice(33, size=20, replace=False))
    arrived[:4] = [0, 1, 2, 3]
    arrived = np.unique(arrived)
    per_frame, gaps = _lost(sent[arrived])
    expected = int(arrived[-1] - arrived[0] + 1 - arrived.size)
    # the first gaps come before the period is known (3 differences): counted from then on
    assert gaps.lost == sum(int(b - a - 1) for a, b in zip(arrived[3:], arrived[4:])) == sum(per_frame[4:])
    assert expected - 3 <= gaps.lost <= expected and gaps.lost > 0


def test_the_expected_period_counts_from_the_first_gap_and_jumps_are_apart():
    stamps = np.array([0, 1, 4, 5, 5, 6, 2000, 2001]) * PERIOD_NS  # 2 lost, a repeat, a pause of 1994 periods
    per_frame, gaps = _lost(stamps, expected_period_ns=PERIOD_NS)
    assert per_frame == [0, 0, 2, 0, 0, 0, 0, 0] and gaps.lost == 2 and gaps.jumps == 1
    _, backwards = _lost(np.array([10, 11, 12, 3, 4, 5, 7]) * PERIOD_NS)  # a restart counting from 3
    assert backwards.lost == 1 and backwards.jumps == 0
    _, steady = _lost(np.arange(50) * PERIOD_NS)
    assert steady.lost == 0
