"""The compiled estimator step (issue 26) against the NumPy reference (:class:`ReferenceEstimator`).

Frames recorded from a closed-loop run of the course on the kinematic engine (what the
estimator is fed in use), then the same frames broken every way the estimator handles:
dropouts, absent IMU, non-finite and out-of-range values, stale and future timestamps,
wrong shapes, a leg off the ground, a reset mid-run, the gate and its forced updates, the
reference odometry's fallback, the covariance caps, a drifted attitude. The two must agree
to 1e-10 relative to each field's scale; the discrete fields exactly.
"""

from __future__ import annotations

import copy
import math
import tracemalloc
from dataclasses import fields, replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numba.core.runtime import _nrt_python as nrt

import quadcrawler as qc
import quadcrawler.control.estimator as estimator_module
from quadcrawler.control import _estimator_kernels as ek
from quadcrawler.control.closed_loop import run_closed_loop
from quadcrawler.control.estimator import Estimator, EstimatorSettings, ReferenceEstimator

RTOL = 1e-10


@pytest.fixture(scope="module")
def recorded():
    """(machine, settings, spec, [(frame, t_now)]) the closed loop fed its estimator over
    2 s of the course (kinematic engine; its estimator is the compiled one)."""
    frames, meta = [], []
    base = estimator_module.Estimator

    class Recording(base):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            meta.append((self.settings, self.spec))

        def step_into(self, frame, t_now=None):  # every sample (step calls it too)
            frames.append((frame, t_now))
            return super().step_into(frame, t_now)

    sc = qc.load_scenario("course")
    estimator_module.Estimator = Recording
    try:
        run_closed_loop(sc, engine="kinematic", duration=2.0)
    finally:
        estimator_module.Estimator = base
    return sc.machine, meta[0][0], meta[0][1], frames


def assert_same(a, b, where=""):
    """Two estimates equal: floats to RTOL of the field's scale (at least 1), the rest exactly."""
    for f in fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, str | tuple | bool | int) and not isinstance(x, float):
            assert x == y, f"{where} {f.name}: {x} != {y}"
            continue
        x, y = np.asarray(x, float), np.asarray(y, float)
        assert x.shape == y.shape, f"{where} {f.name}"
        assert np.array_equal(np.isfinite(x), np.isfinite(y)), f"{where} {f.name}: {x} {y}"
        fin = np.isfinite(x)
        scale = max(1.0, float(np.max(np.abs(x[fin]), initial=0.0)))
        err = float(np.max(np.abs(x[fin] - y[fin]), initial=0.0))
        assert err <= RTOL * scale, f"{where} {f.name}: {err:.3g} (scale {scale:.3g})"


def run_both(machine, st_, spec, seq, ref=None, cmp_=None):
    ref = ReferenceEstimator(machine, st_, spec) if ref is None else ref
    cmp_ = Estimator(machine, st_, spec) if cmp_ is None else cmp_
    out = []
    for k, (f, t) in enumerate(seq):
        a, b = ref.step(f, t), cmp_.step(f, t)
        assert_same(a, b, f"step {k}")
        out.append(a)
    return out, ref, cmp_


def broken(frames, rng):
    """The recorded frames with the guard's cases injected in stretches."""
    out = []
    for k, (f, t) in enumerate(frames):
        v = list(f.valid)
        kw = {}
        if 20 <= k < 60:  # no IMU at the start of the second stretch... and NaN gyro later
            v[0] = False
        if 100 <= k < 110:
            kw["gyro_b"] = np.full(3, np.nan)
        if 120 <= k < 125:
            kw["accel_b"] = np.array([0.0, 0.0, 1e9])  # beyond full scale
        if 130 <= k < 140:
            v[1] = False  # hip encoders out: alpha predicted
        if 145 <= k < 150:
            kw["alpha"] = f.alpha + 0.3  # a jump faster than believable
        if 150 <= k < 160:
            v[3] = False
        if 160 <= k < 163:
            kw["beta"] = np.array([np.inf, 0.0, 0.0, 0.0])
        if 170 <= k < 200:  # leg 2 off the ground: its load pressure drops
            p = np.array(f.pressure, float)
            p[1] = [0.0, 3e5]
            kw["pressure"] = p
        if 200 <= k < 210:
            v[4] = False
        if 210 <= k < 240:
            v[5] = False  # drive torques stale: the thrust no longer taken out
        if k == 250:
            kw["gyro_b"] = np.zeros(2)  # a wrong shape rejects its channel
        if k == 255:
            kw["pressure"] = np.zeros(8)
        fr = replace(f, valid=tuple(v), **kw)
        if k == 260:
            fr = replace(fr, t=math.nan)
        if k == 265:
            t = t + 0.1  # stale: older than two control periods
        if k == 270:
            fr = replace(fr, t=fr.t + 0.5)  # from the future
        if 280 <= k < 283:
            fr = replace(fr, stroke=rng.normal(0.0, 5.0, 4))
        out.append((fr, t))
    return out


@pytest.mark.slow  # the closed-loop recording (about 3 s) and nine passes of the reference
def test_compiled_step_is_the_reference_on_closed_loop_frames(recorded):
    machine, st_, spec, frames = recorded
    assert len(frames) >= 390
    ests, ref, cmp_ = run_both(machine, st_, spec, frames)
    assert ests[0].status == "initialising" and ests[-1].status == "ok"
    # the guard and fallback paths, on the same frames
    seq = broken(frames, np.random.default_rng(0))
    ests, ref, cmp_ = run_both(machine, st_, spec, seq)
    seen = {e.status for e in ests}
    assert seen == {"initialising", "ok", "degraded"}
    assert any(not e.contact[1] for e in ests)  # the three-point support plane was used
    assert any(not e.thrust_compensated for e in ests[210:240])
    # a reset mid-run: initialising again, on both
    ref.reset()
    cmp_.reset()
    ests, _, _ = run_both(machine, st_, spec, frames[100:200], ref, cmp_)
    assert ests[0].status == "initialising"
    # the reference odometry (SVD) every step; the compiled one handing over to it
    slow = replace(st_, fast_odometry=False)
    run_both(machine, slow, spec, frames[:150])
    forced = Estimator(machine, st_, spec)
    forced._sp[ek.SP_FBCOND] = -1.0  # no condition estimate passes: the fallback each step
    run_both(machine, slow, spec, frames[:150], cmp_=forced)
    # the gate and its forced re-levelling; no acceleration compensation (no lag)
    ests, _, _ = run_both(machine, replace(st_, gate_nis=0.05, gate_max_rejects=3), spec,
                          frames[:200])
    assert max(e.accel_gated for e in ests) == 3
    run_both(machine, replace(st_, compensate_acceleration=False), spec, frames[:150])


@pytest.mark.slow  # shares the recording
def test_covariance_caps_and_attitude_drift_take_the_same_path(recorded):
    machine, st_, spec, frames = recorded
    _, ref, cmp_ = run_both(machine, st_, spec, frames[:100])
    # an over-cap covariance is scaled down, a non-finite one replaced by the caps
    for P in (np.diag(np.r_[np.full(3, 10.0), np.full(3, 1e3), np.full(3, 1e6)]),
              np.full((9, 9), np.nan)):
        ref.P = P.copy()
        cmp_._Pc[:] = P
        run_both(machine, st_, spec, frames[100:102], ref, cmp_)
    # a drifted (not quite orthonormal) attitude is re-orthonormalised every 64 steps
    R = ref.R_ab @ (np.eye(3) + 1e-7 * np.array([[0, 1, 0], [0.5, 0, 0], [0, 0, 1]]))
    ref.R_ab = R.copy()
    cmp_._R[:] = R
    run_both(machine, st_, spec, frames[102:200], ref, cmp_)
    np.testing.assert_allclose(cmp_.R_ab @ cmp_.R_ab.T, np.eye(3), atol=1e-14)


MACHINE = qc.load_machine("default")


def _static_frames(n, seed=0):
    """A machine standing still, 2 deg roll, loaded crawlers (no closed loop needed)."""
    from quadcrawler.rotations import rpy_to_matrix
    from quadcrawler.sensors import SensorModel

    spec = MACHINE.sensors
    model = SensorModel(spec, np.random.default_rng(seed))
    f_b = rpy_to_matrix(np.radians([2.0, -1.0, 0.0])).T @ [0.0, 0.0, qc.constants.GRAVITY]
    return [(model.sample(k * spec.dt, np.zeros(3), f_b, np.radians([60.0] * 4), np.zeros(4),
                          None, np.full((4, 2), 2e6)), None) for k in range(n)]


@pytest.fixture(scope="module")
def warm_pair():
    frames = _static_frames(120)
    _, ref, cmp_ = run_both(MACHINE, EstimatorSettings(), None, frames)
    return ref, cmp_, frames[-1][0]


VALUES = st.one_of(st.sampled_from([math.nan, math.inf, -math.inf, 1e300, 1e9, 0.0, -1.0]),
                   st.floats(-1e6, 1e6, allow_nan=False))
CHANNEL_FIELDS = ("gyro_b", "accel_b", "alpha", "stroke", "beta", "pressure", "drive_torque")


@st.composite
def bad_sequences(draw):
    n = draw(st.integers(1, 4))
    seq = []
    for _ in range(n):
        kw = {}
        for name in draw(st.sets(st.sampled_from(CHANNEL_FIELDS), max_size=3)):
            kw[name] = draw(VALUES)
        valid = tuple(draw(st.lists(st.booleans(), min_size=6, max_size=6)))
        dt = draw(st.sampled_from([0.005, 0.0, -0.01, 0.05, math.nan]))
        seq.append((kw, valid, dt))
    return seq


@given(bad_sequences())
@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_compiled_step_is_never_less_finite_than_the_reference(warm_pair, seq):
    ref0, cmp0, last = warm_pair
    ref, cmp_ = copy.deepcopy(ref0), copy.deepcopy(cmp0)
    t = last.t
    for kw, valid, dt in seq:
        t = t + 0.005
        f = replace(last, t=t + (dt if math.isfinite(dt) else 0.0) - 0.005, valid=valid)
        if not math.isfinite(dt):
            f = replace(f, t=dt)
        for name, v in kw.items():
            arr = np.array(getattr(last, name), dtype=float)
            arr.flat[0] = v
            f = replace(f, **{name: arr})
        a, b = ref.step(f, t), cmp_.step(f, t)
        for name in ("roll", "pitch", "height", "yaw_rate", "covariance", "crawler_load"):
            fa, fb = np.isfinite(getattr(a, name)), np.isfinite(getattr(b, name))
            assert np.all(fb | ~fa), name  # finite where the reference is
        assert_same(a, b)


def test_no_allocation_after_warm_up():
    frames = _static_frames(1200, seed=3)
    est = Estimator(MACHINE)
    for f, t in frames[:200]:
        est.step(f, t)
    was = nrt.memsys_stats_enabled()
    nrt.memsys_enable_stats()
    a0 = nrt.memsys_get_stats_alloc()
    tracemalloc.start()
    try:
        c0, _ = tracemalloc.get_traced_memory()
        for f, t in frames[200:1200]:
            est.step_into(f, t)
        c1, _ = tracemalloc.get_traced_memory()
        n_alloc = nrt.memsys_get_stats_alloc() - a0
    finally:
        tracemalloc.stop()
        if not was:
            nrt.memsys_disable_stats()
    # numba's dispatcher wraps each of the 12 array arguments of step_frame (the estimator's
    # 4, the frame's 8) in a handle per call (its only allocations: the kernel allocates
    # none); nothing is kept
    assert n_alloc == 12 * 1000
    assert c1 - c0 <= 512  # bytes: no growth (tracemalloc's own bookkeeping aside)


def test_an_estimate_is_its_own_and_reads_as_a_plain_one():
    """The compiled estimator's estimates (array fields made on first read from a copy of
    its output) hold their values after later steps, and read, replace, copy and pickle
    as :class:`Estimate` fields do; the reference's estimates are the independent values."""
    import pickle

    from quadcrawler.control.estimator import Estimate

    frames = _static_frames(120, seed=5)
    cmp_, ref = Estimator(MACHINE), ReferenceEstimator(MACHINE)
    kept, refs = [], []
    for f, t in frames:
        kept.append(cmp_.step(f, t))
        refs.append(ref.step(f, t))
    for a, b in zip(refs, kept, strict=True):  # every estimate kept, compared after the run
        assert_same(a, b)
    e = kept[-1]
    assert isinstance(e, Estimate)
    names = [fl.name for fl in fields(Estimate)]
    for other in (copy.copy(e), copy.deepcopy(e), pickle.loads(pickle.dumps(e)),
                  replace(e, roll=e.roll)):
        for name in names:
            x, y = getattr(e, name), getattr(other, name)
            if isinstance(x, np.ndarray):
                np.testing.assert_array_equal(x, y)
                assert x.shape == y.shape, name
            else:
                assert x == y, name
    moved = replace(e, roll=0.25, alpha=np.zeros(4))
    assert moved.roll == 0.25 and not moved.alpha.any() and e.alpha.any()
    with pytest.raises(AttributeError):
        e.not_a_field  # noqa: B018
    with pytest.raises(AttributeError):  # frozen as an Estimate is
        e.roll = 0.0
