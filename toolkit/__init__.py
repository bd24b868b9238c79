"""quadload: design, compare and verify controllers for a quadrotor carrying a payload on an
elastic cable, after Zhu & Wang, "Nonlinear Adaptive Control Design for Quadrotor UAV
Transportation System", Drones 2024, 8, 420.

The spine: ``robot/`` (URDF + params.toml) -> :mod:`toolkit.model` (Pinocchio model, CasADi twin)
-> :mod:`toolkit.plant` -> :mod:`toolkit.controllers` -> :mod:`toolkit.inner_loop`
-> :mod:`toolkit.simulate` (``Trajectory``) -> :mod:`toolkit.metrics`, :mod:`verification`.
"""

__version__ = "0.1.0"
