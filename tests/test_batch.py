"""Batched solves (quadcrawler.batch) against the reference (quadcrawler.model).

"Agrees" means: for every state, ``|x_fast - x_ref| <= 1e-12 |x_ref|`` (norm of
the whole answer vector), the residual to 1e-12 of the right-hand side's
scale, and the same rank, status and flags. Near-singular states (a leg within
1e-6 rad of vertical, exactly vertical, the platform pointing into the
ground) are included: the batch hands those whose condition estimate exceeds
``FALLBACK_COND`` to the reference, so they agree exactly.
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
from quadcrawler.batch import (
    coordinated_sprocket_rates_batch,
    forward_twist_batch,
    inverse_rates_batch,
    posture_inverse_batch,
)
from quadcrawler.terrain import SlopeTerrain, StepTerrain

from conftest import random_state

RTOL = 1e-12


def close(fast, ref, scale=None):
    scale = np.linalg.norm(ref) if scale is None else scale
    assert np.linalg.norm(np.asarray(fast) - ref) <= RTOL * max(scale, 1e-300), (fast, ref)


def near_singular_states(machine, rng):
    """Legs within 1e-6 rad of vertical, exactly vertical, horizontal; x_B near the normal."""
    out = []
    for delta in (1e-6, -1e-6, 0.0):
        st = random_state(machine, rng)
        alpha = st.alpha.copy()
        alpha[rng.integers(4)] = np.pi / 2 + delta
        out.append(State(st.position_a, st.R_ab, alpha, outrigger=st.outrigger))
    st = random_state(machine, rng)
    alpha = st.alpha.copy()
    alpha[:2] = np.pi / 2  # two legs vertical
    out.append(State(st.position_a, st.R_ab, alpha, outrigger=st.outrigger))
    alpha = st.alpha.copy()
    alpha[1] = 1e-7  # horizontal leg
    out.append(State(st.position_a, st.R_ab, alpha, outrigger=st.outrigger))
    for pitch in (np.pi / 2 - 1e-7, np.pi / 2):  # x_B (almost) along the normal
        out.append(State.from_rpy(machine, st.alpha, [0.1, pitch, 0.3], [0, 0, 2.0]))
    return out


def stack(states):
    return (np.array([s.position_a for s in states]), np.array([s.R_ab for s in states]),
            np.array([s.alpha for s in states]), np.array([s.outrigger for s in states]))


def same_report(batch, k, ref):
    assert batch.status_name(k) == ref.status
    assert batch.flag_names(k) == ref.flags
    assert batch.rank[k] == ref.rank


@pytest.mark.parametrize("kind", ["random", "near_singular"])
@pytest.mark.parametrize("terrain", [None, SlopeTerrain(grade=0.2, heading=0.7),
                                     StepTerrain(x0=0.5, height_m=0.2, ramp=0.4)],
                         ids=["flat", "slope", "step"])
def test_batched_solves_agree_with_the_reference(machine_and_rng, kind, terrain):
    machine, rng = machine_and_rng
    if kind == "random":
        states = [random_state(machine, rng) for _ in range(12)]
    else:
        states = near_singular_states(machine, rng)
    n = len(states)
    pos, R, alpha, outr = stack(states)
    q_dot = rng.normal(0.0, 0.5, (n, 8))
    twist = rng.normal(0.0, 0.2, (n, 6))
    task = rng.normal(0.0, 0.2, (n, 4))
    arate = rng.normal(0.0, 0.1, (n, 4))
    vx = rng.normal(0.0, 0.3, n)
    f = forward_twist_batch(machine, pos, R, alpha, q_dot, outr, terrain)
    i = inverse_rates_batch(machine, pos, R, alpha, twist, outr, terrain)
    p = posture_inverse_batch(machine, pos, R, alpha, task, outrigger=outr, terrain=terrain)
    c = coordinated_sprocket_rates_batch(machine, pos, R, alpha, arate, vx, outr, terrain)
    for k, st in enumerate(states):
        rf = forward_twist(machine, st, q_dot[k], terrain)
        close(f.twist[k], rf.twist)
        close(f.residual[k], rf.residual, np.linalg.norm(q_dot[k]))
        same_report(f, k, rf)
        ri = inverse_rates(machine, st, twist[k], terrain)
        close(i.q_dot[k], ri.q_dot)
        close(i.residual[k], ri.residual, np.linalg.norm(twist[k]))
        same_report(i, k, ri)
        rp = posture_inverse(machine, st, task[k], terrain=terrain)
        close(p.q_dot[k], rp.q_dot)
        close(p.twist[k], rp.twist)
        close(p.residual[k], rp.residual, np.linalg.norm(task[k]))
        same_report(p, k, rp)
        rc = coordinated_sprocket_rates(machine, st, arate[k], vx[k], terrain)
        close(c.sprocket_rate[k], rc.sprocket_rate)
        close(c.twist[k], rc.twist)
        close(c.residual[k], rc.residual, np.linalg.norm(arate[k]) + abs(vx[k]))
        same_report(c, k, rc)
    for sol in (f, i, p, c):
        for arr in (sol.residual, sol.status, sol.flags):
            assert np.all(np.isfinite(arr))
    if kind == "random":  # well-conditioned states never need the reference
        assert not any(sol.reference.any() for sol in (f, i, p, c))


def test_singular_states_are_finite_and_flagged(default_machine):
    rng = np.random.default_rng(7)
    states = near_singular_states(default_machine, rng)
    level = State.from_rpy(default_machine, [np.pi / 2, 1.0, 1.0, 1.0], [0, 0, 0], [0, 0, 2])
    states.append(level)  # vertical leg on level ground: J* loses rank
    pos, R, alpha, _ = stack(states)
    sol = inverse_rates_batch(default_machine, pos, R, alpha, np.ones((len(states), 6)))
    assert np.all(np.isfinite(sol.q_dot)) and np.all(np.isfinite(sol.residual))
    assert sol.status_name(len(states) - 1) == "rank_deficient"
    assert "rank_7_of_8" in sol.flag_names(len(states) - 1)
    for k in range(3):
        assert any(name.endswith("_vertical") for name in sol.flag_names(k))
        assert sol.status_name(k) != "ok"


def test_other_tasks_and_shapes(default_machine):
    rng = np.random.default_rng(3)
    states = [random_state(default_machine, rng) for _ in range(5)]
    pos, R, alpha, _ = stack(states)
    for task in (("vx", "vz"), ("vx", "vy", "vz", "wx", "wy", "wz"), ("wz",)):
        vals = rng.normal(size=(5, len(task)))
        b = posture_inverse_batch(default_machine, pos, R, alpha, vals, task)
        for k, st in enumerate(states):
            ref = posture_inverse(default_machine, st, vals[k], task)
            close(b.twist[k], ref.twist)
            close(b.q_dot[k], ref.q_dot)
            assert b.status_name(k) == ref.status
    with pytest.raises(ValueError, match="q_dot"):
        forward_twist_batch(default_machine, pos, R, alpha, np.zeros((4, 8)))
    with pytest.raises(ValueError, match="finite"):
        forward_twist_batch(default_machine, pos, R, alpha, np.full((5, 8), np.nan))
    empty = forward_twist_batch(default_machine, np.zeros((0, 3)), np.zeros((0, 3, 3)),
                                np.zeros((0, 4)), np.zeros((0, 8)))
    assert empty.twist.shape == (0, 6)


def test_batched_equals_single_state_kernels(machine_and_rng):
    machine, rng = machine_and_rng
    states = [random_state(machine, rng) for _ in range(8)]
    pos, R, alpha, outr = stack(states)
    q_dot = rng.normal(size=(8, 8))
    twist = rng.normal(size=(8, 6))
    task = rng.normal(size=(8, 4))
    f = forward_twist_batch(machine, pos, R, alpha, q_dot, outr)
    i = inverse_rates_batch(machine, pos, R, alpha, twist, outr)
    p = posture_inverse_batch(machine, pos, R, alpha, task, outrigger=outr)
    tk, tp = 0, np.array([0.0])
    mask = np.array([1, 0, 1, 1, 1, 0])
    for k, st in enumerate(states):
        P = K.machine_params(machine, st.outrigger)
        x = K.pack_state(st.position_a, st.R_ab, st.alpha)
        out = np.zeros(18)
        K.forward_state(P, x, q_dot[k], tk, tp, out)
        np.testing.assert_array_equal(out[:6], f.twist[k])
        np.testing.assert_array_equal(out[6:], f.residual[k])
        out = np.zeros(20)
        K.inverse_state(P, x, twist[k], tk, tp, out)
        np.testing.assert_array_equal(out[:8], i.q_dot[k])
        out = np.zeros(26)
        full = np.zeros(6)
        full[[0, 2, 3, 4]] = task[k]
        K.posture_state(P, x, mask, full, tk, tp, out)
        np.testing.assert_array_equal(out[:6], p.twist[k])
        np.testing.assert_array_equal(out[6:14], p.q_dot[k])
