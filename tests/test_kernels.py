"""Compiled single-state kernels against the reference, and Pinocchio against ours.

"Agrees": ``|x_fast - x_ref| <= 1e-12 |x_ref|`` on well-conditioned states.
At near-singular states (a leg within 1e-6 rad of vertical: J* has a
singular value ~1e-6 of its largest) the single-state kernels, which cannot
hand a state to the reference, agree to ``1e-15 * cond`` relative (cond the
reference's condition number): the answer is then determined by the data
only to that accuracy, and the residuals agree to 1e-12 of the right-hand side.
"""

from __future__ import annotations

import numpy as np
import pytest

from quadcrawler import (
    State,
    coordinated_sprocket_rates,
    forward_twist,
    inverse_rates,
    posture_inverse,
)
from quadcrawler import _kernels as K
from quadcrawler.model import DEFAULT_TASK, TWIST_NAMES
from quadcrawler.terrain import SlopeTerrain

from conftest import random_state


def rel(a, b):
    return np.linalg.norm(np.asarray(a) - b) / max(np.linalg.norm(b), 1e-300)


def args(machine, st, terrain=None):
    tk, tp = (terrain.kernel_params() if terrain is not None else (0, np.array([0.0])))
    return (K.machine_params(machine, st.outrigger), K.pack_state(st.position_a, st.R_ab,
                                                                  st.alpha), int(tk),
            np.ascontiguousarray(tp, dtype=float))


@pytest.mark.parametrize("terrain", [None, SlopeTerrain(grade=0.15, heading=-0.4)],
                         ids=["flat", "slope"])
def test_single_state_kernels_agree_with_the_reference(machine_and_rng, terrain):
    machine, rng = machine_and_rng
    mask = np.array([1 if n in DEFAULT_TASK else 0 for n in TWIST_NAMES])
    for _ in range(10):
        st = random_state(machine, rng)
        P, x, tk, tp = args(machine, st, terrain)
        q_dot = rng.normal(size=8)
        out = np.zeros(18)
        K.forward_state(P, x, q_dot, tk, tp, out)
        ref = forward_twist(machine, st, q_dot, terrain)
        assert rel(out[:6], ref.twist) < 1e-12
        assert np.linalg.norm(out[6:] - ref.residual) < 1e-12 * np.linalg.norm(q_dot)

        twist = rng.normal(size=6)
        out = np.zeros(20)
        rank, cond = K.inverse_state(P, x, twist, tk, tp, out)
        ref = inverse_rates(machine, st, twist, terrain)
        assert rel(out[:8], ref.q_dot) < 1e-12
        assert rank == ref.rank and cond == pytest.approx(ref.condition_number, rel=1e-9)

        task = rng.normal(size=4)
        full = np.zeros(6)
        full[mask == 1] = task
        out = np.zeros(26)
        ok, _ = K.posture_state(P, x, mask, full, tk, tp, out)
        ref = posture_inverse(machine, st, task, terrain=terrain)
        assert ok == 1
        assert rel(out[:6], ref.twist) < 1e-12 and rel(out[6:14], ref.q_dot) < 1e-12
        assert np.linalg.norm(out[14:] - ref.residual) < 1e-12 * np.linalg.norm(task)

        arate, vx = rng.normal(size=4), float(rng.normal())
        out = np.zeros(22)
        K.coordinated_state(P, x, arate, vx, tk, tp, out)
        ref = coordinated_sprocket_rates(machine, st, arate, vx, terrain)
        assert rel(out[:4], ref.sprocket_rate) < 1e-12
        fwd = forward_twist(machine, st, ref.q_dot, terrain)  # what the simulator uses
        assert rel(out[4:10], fwd.twist) < 1e-12


def test_near_singular_single_state(machine_and_rng):
    machine, rng = machine_and_rng
    mask = np.array([1 if n in DEFAULT_TASK else 0 for n in TWIST_NAMES])
    for delta in (1e-6, -1e-6, 1e-4):
        st = random_state(machine, rng)
        alpha = st.alpha.copy()
        alpha[rng.integers(4)] = np.pi / 2 + delta
        st = State(st.position_a, st.R_ab, alpha, outrigger=st.outrigger)
        P, x, tk, tp = args(machine, st)
        twist = rng.normal(size=6)
        out = np.zeros(20)
        rank, _ = K.inverse_state(P, x, twist, tk, tp, out)
        ref = inverse_rates(machine, st, twist)
        assert rank == ref.rank
        assert rel(out[:8], ref.q_dot) < max(1e-12, 1e-15 * ref.condition_number)
        assert np.linalg.norm(out[8:] - ref.residual) < 1e-12 * np.linalg.norm(twist)
        task = rng.normal(size=4)
        full = np.zeros(6)
        full[mask == 1] = task
        out = np.zeros(26)
        K.posture_state(P, x, mask, full, tk, tp, out)
        ref = posture_inverse(machine, st, task)
        assert rel(out[6:14], ref.q_dot) < max(1e-12, 1e-15 * ref.condition_number)
        assert np.linalg.norm(out[14:] - ref.residual) < 1e-12 * np.linalg.norm(task)
        assert np.all(np.isfinite(out))


def test_vertical_leg_on_level_ground_gives_the_minimum_norm_rates(default_machine):
    st = State.from_rpy(default_machine, [np.pi / 2, 1.0, 1.0, 1.0], [0, 0, 0], [0, 0, 2])
    P, x, tk, tp = args(default_machine, st)
    twist = np.array([0.1, 0.0, 0.05, 0.01, 0.02, 0.0])
    out = np.zeros(20)
    rank, cond = K.inverse_state(P, x, twist, tk, tp, out)
    ref = inverse_rates(default_machine, st, twist)
    assert rank == ref.rank == 7 and cond > 1e10
    assert rel(out[:8], ref.q_dot) < 1e-12


def test_pinocchio_forward_solve_matches_ours(machine_and_rng):
    pytest.importorskip("pinocchio")
    from quadcrawler.bench import PinocchioForwardModel

    machine, rng = machine_and_rng
    pm = PinocchioForwardModel(machine)
    for _ in range(5):
        st = random_state(machine, rng)
        q_dot = rng.normal(size=8)
        twist, residual = pm.forward_twist(st, q_dot)
        ref = forward_twist(machine, st, q_dot)
        assert rel(twist, ref.twist) < 1e-12
        np.testing.assert_allclose(residual, ref.residual, atol=1e-12 * np.linalg.norm(q_dot))
