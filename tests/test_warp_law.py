"""Warp gaps from crawler loads (:func:`~quadcrawler.control.ground_inputs.warp_gaps`)."""

from __future__ import annotations

import numpy as np
import pytest

from quadcrawler.constants import GRAVITY
from quadcrawler.control.ground_inputs import warp_gaps
from quadcrawler.scenario import load_scenario

MACHINE = load_scenario("course").machine
Q = 0.25 * MACHINE.total_mass * GRAVITY


def test_diagonal_law_by_hand():
    loads = np.array([1.2, 0.8, 0.9, 1.1]) * Q  # legs 1 and 4 carry 0.3 Q more than 2 and 3
    g = warp_gaps(MACHINE, loads, 0.01, low_share=0.0)
    w = 0.25 * (1.2 - 0.8 - 0.9 + 1.1)  # 0.15 of a quarter
    np.testing.assert_allclose(g, [-w * 0.01, w * 0.01, w * 0.01, -w * 0.01], rtol=1e-12)
    # a pitch or roll shift of the loads is no warp: no gap
    assert np.allclose(warp_gaps(MACHINE, np.array([1.3, 1.3, 0.7, 0.7]) * Q, 0.01), 0.0)


def test_one_sided_law_adds_only_for_an_unloaded_crawler():
    loads = np.array([0.05, 1.0, 1.0, 1.0]) * Q  # crawler 1 nearly unloaded
    diag = warp_gaps(MACHINE, loads, 0.01, low_share=0.25, lift_gap=0.0)
    both = warp_gaps(MACHINE, loads, 0.01, low_share=0.25, lift_gap=0.1)
    np.testing.assert_allclose(both - diag, [0.2 * 0.1, 0.0, 0.0, 0.0], rtol=1e-12)
    assert both[0] > 0.0  # reads as hanging: the feedback presses it down


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_loads_read_no_gap(bad):
    loads = np.array([bad, 1.0, 1.0, 1.0]) * Q
    g = warp_gaps(MACHINE, loads, 0.01, low_share=0.25, lift_gap=0.1)
    assert np.all(np.isfinite(g)) and np.allclose(g, 0.0)
