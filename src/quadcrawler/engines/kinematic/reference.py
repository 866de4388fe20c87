"""The plain (NumPy) kinematic simulator the compiled one is tested against.
"""

from __future__ import annotations

import numpy as np

from ...contact import initial_state, project_to_contact
from ...kinematics import contact_gaps
from ...model import coordinated_sprocket_rates, forward_twist
from ...scenario import Scenario
from ...slip import forward_twist_model
from ...state import State, pack_rates
from ...trajectory import Trajectory
from .simulator import allocate_outputs

__all__ = ["simulate_reference"]


def simulate_reference(scenario: Scenario, n_steps: int | None = None) -> Trajectory:
    """The same integration in plain Python over the reference model.

    Slow (a few hundred steps per second); it exists so tests can hold the
    compiled simulator to it. Rows, columns and the joint-limit handling are
    as in :func:`simulate`.
    """
    from scipy.spatial.transform import Rotation

    m, inp, dt, terrain = scenario.machine, scenario.inputs, scenario.dt, scenario.terrain
    n = (scenario.n_steps if n_steps is None else n_steps) + 1
    st0 = initial_state(scenario)
    p, R, alpha, beta = st0.position_a.copy(), st0.R_ab.copy(), st0.alpha.copy(), np.zeros(4)
    out = allocate_outputs(n)

    def rates(t: float, p: np.ndarray, R: np.ndarray, alpha: np.ndarray):
        ar = inp.alpha_rate_at(t)
        ar[(alpha >= m.alpha_upper) & (ar > 0.0)] = 0.0
        ar[(alpha <= m.alpha_lower) & (ar < 0.0)] = 0.0
        state = State(p, R, alpha, outrigger=scenario.initial_outrigger)
        if inp.sprocket == "coordinated":
            br = coordinated_sprocket_rates(
                m, state, ar, inp.forward_speed_at(t), terrain
            ).sprocket_rate
        else:
            br = inp.sprocket_rate_at(t)
        if scenario.forward_model.kind == "least-squares":
            sol = forward_twist(m, state, pack_rates(ar, br), terrain)
        else:
            sol = forward_twist_model(m, state, pack_rates(ar, br), scenario.forward_model,
                                      terrain)
        return ar, br, sol

    def dexpinv(th: np.ndarray, w: np.ndarray) -> np.ndarray:
        # R = R0 exp(S(th)), body angular velocity w: th_dot = dexp_{-th}^{-1}(w)
        c = np.cross(th, w)
        return w + 0.5 * c + np.cross(th, c) / 12.0

    for k in range(n):
        t = k * dt
        ar, br, sol = rates(t, p, R, alpha)
        out["p"][k], out["R"][k], out["alpha"][k], out["beta"][k] = p, R, alpha, beta
        out["twist"][k], out["ar"][k], out["br"][k] = sol.twist, ar, br
        out["res"][k] = sol.residual_norm
        out["gap"][k] = contact_gaps(m, State(p, R, alpha, outrigger=scenario.initial_outrigger),
                                     terrain)
        out["cmd"][k] = inp.alpha_rate_at(t)
        if k == n - 1:
            break
        ks_th, ks_p, ks_a, ks_b = [], [], [], []
        th = np.zeros(3)
        for stage, c in enumerate((0.0, 0.5 * dt, 0.5 * dt, dt)):
            if stage == 0:
                Rs, s_ar, s_br, s_sol = R, ar, br, sol
            else:
                th = c * ks_th[-1]
                Rs = R @ Rotation.from_rotvec(th).as_matrix()
                s_ar, s_br, s_sol = rates(t + c, p + c * ks_p[-1], Rs, alpha + c * ks_a[-1])
            ks_th.append(dexpinv(th, s_sol.twist[3:]))
            ks_p.append(Rs @ s_sol.twist[:3])
            ks_a.append(s_ar)
            ks_b.append(s_br)

        def comb(ks: list[np.ndarray]) -> np.ndarray:
            return dt / 6.0 * (ks[0] + 2.0 * ks[1] + 2.0 * ks[2] + ks[3])

        R = R @ Rotation.from_rotvec(comb(ks_th)).as_matrix()
        p = p + comb(ks_p)
        alpha = np.clip(alpha + comb(ks_a), m.alpha_lower, m.alpha_upper)
        beta = beta + comb(ks_b)
        if scenario.correction != "none":
            corrected, _ = project_to_contact(
                m, State(p, R, alpha, outrigger=scenario.initial_outrigger), terrain,
                scenario.correction, 1,
            )
            p, R, alpha = (corrected.position_a.copy(), corrected.R_ab.copy(),
                           corrected.alpha.copy())
    return Trajectory(
        t=np.arange(n) * dt, position_a=out["p"], R_ab=out["R"], twist_b=out["twist"],
        alpha=out["alpha"], alpha_rate=out["ar"], sprocket_rate=out["br"], residual=out["res"],
        beta=out["beta"], gap=out["gap"], engine="kinematic",
    )
