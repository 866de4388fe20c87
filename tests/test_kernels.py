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
    from quadcrawler.app.bench import PinocchioForwardModel

    machine, rng = machine_and_rng
    pm = PinocchioForwardModel(machine)
    for _ in range(5):
        st = random_state(machine, rng)
        q_dot = rng.normal(size=8)
        twist, residual = pm.forward_twist(st, q_dot)
        ref = forward_twist(machine, st, q_dot)
        assert rel(twist, ref.twist) < 1e-12
        np.testing.assert_allclose(residual, ref.residual, atol=1e-12 * np.linalg.norm(q_dot))
        # the pure Pinocchio + NumPy path of the benchmark (flat ground, frames in NumPy)
        assert rel(pm.forward_twist_flat(st, q_dot), ref.twist) < 1e-12


# --------------------------------------------------------------------------- simulator fast paths


@pytest.mark.slow
def test_forward_solve_is_skipped_only_where_the_coordinated_twist_is_least_squares():
    """The simulator skips the forward solve when the coordinated solution meets all
    twelve no-slip equations (K._coordinated_is_least_squares); there the skipped twist
    is the forward model's to round-off, and elsewhere the check refuses."""
    from quadcrawler.contact import initial_state
    from quadcrawler.scenario import load_scenario

    sc = load_scenario("pitch")
    st = initial_state(sc)
    P = K.machine_params(sc.machine, st.outrigger)
    geo = np.zeros(K.GEO_SIZE)
    ws = np.zeros(K.WS_SIZE)
    for arate, skipped in ((np.radians([4.0, 4.0, -4.0, -4.0]), True),
                           (np.radians([5.0, -3.0, 2.0, 4.0]), False)):
        K.geometry(P, st.alpha, st.position_a, st.R_ab, 0, np.array([0.0]), geo)
        br, tw, res = np.zeros(4), np.zeros(6), np.zeros(12)
        K.coordinated_from_geometry(P, geo, arate, 0.0, br, tw, ws)
        assert K._coordinated_is_least_squares(P, geo, arate, br, tw, res) is skipped
        tw_ls, res_ls = np.zeros(6), np.zeros(12)
        K.forward_from_geometry(P, geo, arate, br, tw_ls, res_ls)
        if skipped:
            assert np.linalg.norm(tw - tw_ls) <= 1e-13 * np.linalg.norm(tw)
            assert np.linalg.norm(res) < 1e-15


def test_skipping_simulator_matches_the_reference():
    """Mirrored legs, coordinated sprockets (every stage skips the forward solve)."""
    import dataclasses

    from quadcrawler.engines.kinematic.reference import simulate_reference
    from quadcrawler.engines.kinematic.simulator import simulate
    from quadcrawler.scenario import load_scenario

    sc = dataclasses.replace(load_scenario("pitch"), duration=2.5, dt=0.01)
    fast = simulate(sc).trajectory
    ref = simulate_reference(sc)
    for name in ("position_a", "R_ab", "twist_b", "alpha", "alpha_rate", "sprocket_rate",
                 "residual", "beta", "gap"):
        np.testing.assert_allclose(getattr(fast, name), getattr(ref, name), atol=1e-11,
                                   err_msg=name)


def test_sincos_shift_matches_libm():
    rng = np.random.default_rng(3)
    for a, d in zip(rng.uniform(-3.5, 3.5, 2000), rng.uniform(-0.049, 0.049, 2000),
                    strict=True):
        c, s = K._sincos_shift(np.cos(a), np.sin(a), d)
        assert abs(c - np.cos(a + d)) <= 4e-16 and abs(s - np.sin(a + d)) <= 4e-16
    c, s = K._sincos_shift(1.0, 0.0, 0.2)  # too large a step: the caller uses libm
    assert np.isnan(c) and np.isnan(s)


def test_ldl5_matches_cholesky_including_a_zeroed_pivot():
    rng = np.random.default_rng(5)
    for rank in (5, 4):
        A = rng.normal(size=(8, rank)) @ rng.normal(size=(rank, 5))
        M = A.T @ A
        if rank == 4:  # an exactly dependent last column: its pivot is zeroed
            M[:, 4] = M[:, 3]
            M[4, :] = M[3, :]
        b = rng.normal(size=5)
        ws = np.zeros(64)
        ws[0:25] = M.ravel()
        ws[25:30] = b
        cond_ref = K._chol_solve(ws, 0, 5, 25, 30)
        up = [M[i, j] for i in range(5) for j in range(i, 5)]
        *x, cond = K._ldl5(*up, *b)
        np.testing.assert_allclose(x, ws[30:35], rtol=1e-9, atol=1e-12)
        assert (np.isinf(cond) and np.isinf(cond_ref)) or np.isclose(cond, cond_ref)


def _run_in_chunks(sc, chunk):
    import quadcrawler.engines.kinematic.simulator as sim
    from quadcrawler.contact import initial_state

    n = sc.n_steps + 1
    st0 = initial_state(sc)
    st = [st0.position_a.copy(), st0.R_ab.copy(), st0.alpha.copy(), st0.beta.copy()]
    args = sim._kernel_args(sc)
    out = sim.allocate_outputs(n)
    for k in range(0, n, chunk):
        sim._run_chunk(k, min(k + chunk, n), sc.dt, st, args, out)
    return out


def test_simulator_does_not_depend_on_its_chunking():
    """sin/cos of alpha are carried across steps and evaluated exactly at every
    SINCOS_EXACT_EVERY-th row and at each call's first row: chunks that are multiples of
    that period give the same run bit for bit, any other chunking agrees to round-off."""
    import dataclasses

    from quadcrawler.engines.kinematic.simulator import _CHUNK
    from quadcrawler.scenario import load_scenario

    assert _CHUNK % K.SINCOS_EXACT_EVERY == 0
    sc = dataclasses.replace(load_scenario("pitch"), duration=2.5)
    whole = _run_in_chunks(sc, sc.n_steps + 1)
    chunked = _run_in_chunks(sc, 2 * K.SINCOS_EXACT_EVERY)
    odd = _run_in_chunks(sc, 37)
    assert np.abs(whole["alpha"]).max() > 0.0 and np.ptp(whole["alpha"][:, 0]) > 1e-3
    for name in whole:
        np.testing.assert_array_equal(chunked[name], whole[name], err_msg=name)
        np.testing.assert_allclose(odd[name], whole[name], rtol=0, atol=1e-13, err_msg=name)


def test_borrowed_view_shares_the_data_and_leaves_the_owner_alone():
    import sys

    from numba import njit

    @njit
    def fill(a):
        v = K._borrowed(a)
        for i in range(v.size):
            v[i] = i + 1.0
        return v.shape[0]

    a = np.zeros(5)
    before = sys.getrefcount(a)
    for _ in range(3):
        assert fill(a) == 5
    assert sys.getrefcount(a) == before
    np.testing.assert_array_equal(a, [1.0, 2.0, 3.0, 4.0, 5.0])
