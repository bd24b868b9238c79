"""The paper's comparative PID with swing feedback, eq. (56), with the paper's gains.

    F_x = -k_p,x e_x - k_i,x int e_x - k_d,x x_dot + k_gp,x alpha + k_gi,x int alpha + k_gd,x alpha_dot
    F_y = -k_p,y e_y - k_i,y int e_y - k_d,y y_dot + k_gp,y beta  + k_gi,y int beta  + k_gd,y beta_dot
    F_z = -k_p,z e_z - k_i,z int e_z - k_d,z z_dot + (M + m) g

The swing terms enter with the sign that moves the quad toward the payload (alpha > 0 puts the
payload on the +x side); F_z carries the weight of both bodies (the note). Internal state: the
five integrals.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from toolkit.controllers.base import CasadiLawController, check_keys, gains
from toolkit.state import OBS, Layout

PID_P = Layout("pid_params", [("k_p", 3), ("k_i", 3), ("k_d", 3), ("k_gp", 2), ("k_gi", 2), ("k_gd", 2), ("R_d", 3), ("F_hover", 1)])
PID_Z = Layout("pid_state", [("int_e", 3), ("int_swing", 2)])
PID_KEYS = ("k_p", "k_i", "k_d", "k_swing_p", "k_swing_i", "k_swing_d")

_LAW: list[ca.Function] = []


def pid_law() -> ca.Function:
    if _LAW:
        return _LAW[0]
    obs, z, p = ca.SX.sym("obs", OBS.size), ca.SX.sym("z", PID_Z.size), ca.SX.sym("p", PID_P.size)
    e = obs[OBS.R_b] - p[PID_P.R_d]
    swing = ca.vertcat(obs[OBS.alpha], obs[OBS.beta])
    swing_rate = ca.vertcat(obs[OBS.alpha_dot], obs[OBS.beta_dot])
    pos = -p[PID_P.k_p] * e - p[PID_P.k_i] * z[PID_Z.int_e] - p[PID_P.k_d] * obs[OBS.R_b_dot]
    sw = p[PID_P.k_gp] * swing + p[PID_P.k_gi] * z[PID_Z.int_swing] + p[PID_P.k_gd] * swing_rate
    F = pos + ca.vertcat(sw, p[PID_P.F_hover])
    _LAW.append(ca.Function("pid_law", [obs, z, p], [F, ca.vertcat(e, swing)], ["obs", "z", "p"], ["F", "z_dot"]))
    return _LAW[0]


def pid_params(scenario, system) -> np.ndarray:
    t = scenario.table("pid")
    check_keys(t, "pid", PID_KEYS)
    P = system.params
    return PID_P.pack(
        k_p=gains(t, "pid", "k_p", 3), k_i=gains(t, "pid", "k_i", 3, strict=False), k_d=gains(t, "pid", "k_d", 3),
        k_gp=gains(t, "pid", "k_swing_p", 2, strict=False), k_gi=gains(t, "pid", "k_swing_i", 2, strict=False),
        k_gd=gains(t, "pid", "k_swing_d", 2, strict=False),
        R_d=np.asarray(scenario.task.set_point), F_hover=P.total_mass * P.gravity,
    )


def make_pid(scenario, system) -> CasadiLawController:
    return CasadiLawController(
        "pid", pid_law(), pid_params(scenario, system), np.zeros(PID_Z.size), 1.0 / scenario.rates.position_hz,
        z_names=("int_e_x", "int_e_y", "int_e_z", "int_alpha", "int_beta"), logged=(),
    )
