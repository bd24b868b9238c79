"""Planted faults: copies of a law with a known defect, so tests can check that the verification
catches them (it must never rubber-stamp).

``flip_damping``: the damping term's sign flipped inside the law (K_d -> -K_d in its parameter
vector, so W = ... + K_d R_b_dot): the proof's V_dot = -R_b_dot^T K_d R_b_dot turns into
+R_b_dot^T K_d R_b_dot, and V_dot > 0 must show up wherever the quad moves.
"""

from __future__ import annotations

import copy

from toolkit.controllers.energy_blf import ENERGY_P
from toolkit.errors import QuadloadError

FAULTS = ("flip_damping",)


def planted(name: str, controller):
    if name not in FAULTS:
        raise QuadloadError(f"unknown planted fault '{name}'; valid: {', '.join(FAULTS)}")
    if controller.name not in ("proposed", "energy"):
        raise QuadloadError(f"fault '{name}' applies to the energy-based laws, not '{controller.name}'")
    faulty = copy.copy(controller)
    p = controller.p.copy()
    p[ENERGY_P.k_d] = -p[ENERGY_P.k_d]
    faulty.p = p
    # rebind the wrapper's buffers to the faulty parameter vector
    type(controller).__init__(faulty, controller.name, controller.law, p, controller.z0, controller.dt,
                              z_names=controller.z_names, z_lower=controller.z_lower, z_upper=controller.z_upper,
                              domain=controller.domain, logged=controller.signal_names)
    return faulty
