"""Where the barrier weight k_f in examples/scenarios/base.toml comes from (the paper gives none).

Near hover and away from the barrier, axis i of the paper's law behaves like
    (M + m) x_i'' = -(k_f,i / A_ii) e_i - (k_d,i / A_ii) x_i',   A = K_b - c (K_b - K_h) eta eta^T,
with A_xx = k_b,x, A_yy = k_b,y, A_zz = k_b,z - c (k_b,z - k_h,z) at eta = -e3. Critical damping of
that position mode gives k_f,i = (k_d,i / A_ii)^2 A_ii / (4 (M + m)). This script prints the values
and the eigenvalues of the full closed loop (design model + law) linearised at hover, so the
choice can be checked: ``python examples/derive_kf.py``.
"""

import casadi as ca
import numpy as np

from toolkit.controllers.energy_blf import ENERGY_P, energy_law, energy_params
from toolkit.design_model import DesignModel
from toolkit.run import system_for
from toolkit.scenario import load_scenario
from toolkit.state import DESIGN, OBS


def critical_kf(scenario, system) -> np.ndarray:
    t = scenario.table("controller")
    k_b, k_h, k_d = (np.asarray(t[k], float) for k in ("k_b", "k_h", "k_d"))
    P = system.params
    c = P.payload_mass / P.total_mass
    A = k_b.copy()
    A[2] = k_b[2] - c * (k_b[2] - k_h[2])
    return (k_d / A) ** 2 * A / (4 * P.total_mass)


def closed_loop_eigenvalues(scenario, system) -> np.ndarray:
    p, _ = energy_params(scenario, system)
    pd = DesignModel.params_vector(system.params)
    x = ca.SX.sym("x", DESIGN.size)
    obs = ca.SX.zeros(OBS.size)
    for name in ("R_b", "R_b_dot", "alpha", "beta", "alpha_dot", "beta_dot"):
        obs[getattr(OBS, name)] = x[getattr(DESIGN, name)]
    obs[OBS.L] = pd[2]
    F, _ = energy_law(True, True)(obs, pd[2], p)
    J = ca.Function("J", [x], [ca.jacobian(system.design.f(x, F, pd), x)])
    x_ref = np.zeros(DESIGN.size)
    x_ref[DESIGN.R_b] = p[ENERGY_P.R_d]
    return np.linalg.eigvals(np.asarray(J(x_ref)))


if __name__ == "__main__":
    sc = load_scenario("case2")
    sy = system_for(sc)
    kf = critical_kf(sc, sy)
    print("critically damped position modes: k_f =", np.round(kf, 3).tolist())
    for case in ("case1", "case2"):
        s = load_scenario(case, [f"controller.k_f={','.join(f'{v:.3f}' for v in kf)}"])
        ev = closed_loop_eigenvalues(s, sy)
        ev = ev[np.argsort(-ev.real)]
        print(f"{case}: closed loop at the set point, slowest modes: {np.round(ev[:6], 3).tolist()}")
