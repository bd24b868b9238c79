"""NMPC position controller on the design model (issue 4): hard constraints, two solvers.

Like the other position controllers it maps the observation to the force command F [N, world
frame] at the position-loop rate; the inner loop, plant and rotor limits are the shared ones.

Optimal control problem (multiple shooting, solved afresh at every control step)
-------------------------------------------------------------------------------
Design model x_dot = f(x, F, p) (the paper's eqs. 9-11, ``system.design.f``: the Function the
LQR linearises), x = (R_b, alpha, beta, R_b_dot, alpha_dot, beta_dot) in the DESIGN layout.
Grid: N intervals over the horizon T; the first interval is one position-loop period h_0 (the
time the first input is actually held), the other N - 1 share T - h_0 equally. Decision
variables w = (x_0, F_0, x_1, F_1, ..., x_{N-1}, F_{N-1}, x_N) (the OCP order HPIPM needs).

    min  sum_k c_k dx_k^T Q dx_k + sum_k h_k dF_k^T R dF_k + dx_N^T P dx_N
         dx = x - x*, dF = F - F*, x* = (R_d, 0...), F* = (M + m) g e3,
         c_k = (h_{k-1} + h_k) / 2 (trapezoid rule for the integral of dx^T Q dx; the last node's
         h_{N-1}/2 Q is added to the terminal weight), P the LQR's Riccati solution for the same
         Q, R (toolkit.controllers.lqr.lqr_design): the cost of the infinite tail near hover.
    s.t. x_0 = measured state;  x_{k+1} = Phi(x_k, F_k, h_k)  (RK4, ``rk4_steps`` steps per interval)
         |R_b,i| <= k_c,i - box_margin             (nodes 1..N: the barrier's box, eq. 22's set)
         |alpha|, |beta| <= max_swing              (nodes 1..N)
         |F| <= max_thrust_fraction * 4 f_max      (the inner loop clips thrust at 4 f_max)
         tilt of F <= max_tilt (inner_loop.max_tilt_deg), as the regular octagon inscribed in the
             cone: cos(a_j) F_x + sin(a_j) F_y <= cos(pi/8) tan(max_tilt) F_z, a_j = j pi/4 (linear,
             exact in every QP; at most 7.6 % of the horizontal force is given away)
         F_z >= inner_loop.min_vertical_force

Solvers (both start from the previous plan shifted by one control period, the state overwritten
with the measurement)
- ``rti`` (real-time path): one Gauss-Newton SQP iteration per control step (real-time iteration,
  Diehl 2005): linearise the constraints at the warm start, solve one convex QP with the constant
  cost Hessian, take the full step. QP: HPIPM (Riccati-based interior point, exploits the OCP
  stages) or qrqp. Only the first step (before the loop runs) iterates to convergence.
- ``reference`` (converged): the same SQP iterated until the KKT residuals are below ``tol``
  (primal: constraint violation; dual: |grad f + J^T lam_g + lam_x|_inf), or, with
  ``reference = "ipopt"`` / ``"sqpmethod"``, CasADi's nlpsol on the same NLP (slow; a cross-check).
The constraint values and Jacobians come from one CasADi Function built with MX around a per-stage
SX Function (small C: the fully expanded SX problem is not generated), compiled to C once and
cached by hash (toolkit.codegen: $QUADLOAD_CACHE, else <repo>/.cache/quadload).

Failures are visible: a solve that fails or does not converge is not used; the controller applies
the previous plan shifted to now (open loop, for at most ``plan_hold_s``, and not when the measured
state is outside the constraint set: no plan starts there), then the LQR with the same Q, R, and
the next solve restarts from an LQR rollout. It records per control step the signals
``nmpc_status`` (:class:`NmpcStatus`: 0 solved, 1 not converged, 2 QP failed, 3 infeasible state),
``nmpc_fallback`` (:class:`Fallback`: 0 none, 1 last plan, 2 LQR), ``nmpc_solve_time`` [s, wall
clock of the solve], ``nmpc_iterations`` (SQP iterations), ``nmpc_failures`` (running count of
steps whose status was not SOLVED), ``nmpc_plan_fallbacks`` and ``nmpc_lqr_fallbacks`` (running
counts of the steps each fallback served). A failure at the first step (no plan from the initial state)
stops the run with ExitStatus.SOLVER_FAILED; a scenario whose initial state or set point the
constraints exclude is a QuadloadError before anything runs.
"""

from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np
import scipy.sparse as sp

from toolkit.codegen import CompileInfo, compile_cached
from toolkit.controllers.base import check_keys, gains
from toolkit.controllers.lqr import LqrDesign, lqr_design
from toolkit.design_model import DesignModel
from toolkit.errors import QuadloadError
from toolkit.simulate import ControllerStop, ExitStatus
from toolkit.state import DESIGN, DESIGN_PARAMS, OBS, Layout

N_TILT = 8  # facets of the tilt pyramid
F_Z = 2  # F = (F_x, F_y, F_z) [N, world frame]: index of the vertical component
STAGE = Layout("nmpc_stage_vars", [("x", DESIGN.size), ("F", 3)])  # one stage's decision variables
ROWS = Layout("nmpc_stage_rows", [("gap", DESIGN.size), ("thrust", 1), ("tilt", N_TILT)])  # one stage's constraints

NMPC_KEYS = ("path", "horizon_s", "intervals", "rk4_steps", "Q", "R", "max_swing_deg", "max_thrust_fraction",
             "box_margin_m", "plan_hold_s", "qp_solver", "reference", "tol", "max_iter", "compile")
PATHS = ("rti", "reference")
QP_SOLVERS = ("hpipm", "qrqp")  # tested here; osqp and daqp were unusable in the prototype (issue 4)
NLPSOLS = ("ipopt", "sqpmethod")  # CasADi NLP solvers the reference may use instead of its own SQP

SIGNALS = ("nmpc_status", "nmpc_fallback", "nmpc_solve_time", "nmpc_iterations", "nmpc_failures",
           "nmpc_plan_fallbacks", "nmpc_lqr_fallbacks")


class NmpcStatus(enum.IntEnum):
    """``nmpc_status``: how the step's solve went."""

    SOLVED = 0  # reference: KKT tolerances met; rti: the QP was solved and its step taken
    NOT_CONVERGED = 1  # the SQP hit max_iter (or the nlpsol did not report success)
    QP_FAILED = 2  # the QP solver failed (infeasible linearisation, its iteration limit, NaN)
    INFEASIBLE_STATE = 3  # the solve failed and the measured state is outside the constraint set


class Fallback(enum.IntEnum):
    """``nmpc_fallback``: where the applied F came from."""

    NONE = 0  # the step's own solution
    PLAN = 1  # the last good plan, shifted to now
    LQR = 2  # the LQR (no usable plan left)


def params_layout(N: int) -> Layout:
    """The compiled Functions' parameter vector: interval lengths, design params, limits."""
    return Layout("nmpc_params", [("h", N), ("design", DESIGN_PARAMS.size), ("F_max", 1), ("tilt_slope", 1)])


# --- settings -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class NmpcSettings:
    """The validated [nmpc] table."""

    path: str
    horizon_s: float
    intervals: int
    rk4_steps: int
    Q: tuple[float, ...]
    R: tuple[float, ...]
    max_swing_deg: float
    max_thrust_fraction: float
    box_margin_m: float
    plan_hold_s: float
    qp_solver: str
    reference: str
    tol: float
    max_iter: int
    compile: bool


def _number(t, key: str, low: float, high: float, low_open: bool = True, integer: bool = False) -> float:
    v = t.get(key)
    name = f"nmpc.{key}"
    if v is None:
        raise QuadloadError(f"scenario is missing '{name}'")
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise QuadloadError(f"scenario '{name}' = {v!r} must be a finite number")
    if integer and v != int(v):
        raise QuadloadError(f"scenario '{name}' = {v!r} must be a whole number")
    ok = (v > low if low_open else v >= low) and v <= high
    if not ok:
        raise QuadloadError(f"scenario '{name}' = {v:g} is out of range: must be {'>' if low_open else '>='} {low:g} and <= {high:g}")
    return int(v) if integer else float(v)


def _choice(t, key: str, valid: tuple[str, ...], available=None) -> str:
    v = t.get(key)
    name = f"nmpc.{key}"
    if not isinstance(v, str) or v not in valid or (available is not None and not available(v)):
        have = [s for s in valid if available is None or available(s)]
        raise QuadloadError(f"scenario '{name}' = {v!r} is not available; valid: {', '.join(have)}")
    return v


def nmpc_settings(scenario) -> NmpcSettings:
    """Read and check the scenario's [nmpc] table (errors name the key and its range)."""
    t = scenario.table("nmpc")
    check_keys(t, "nmpc", NMPC_KEYS)
    for key in NMPC_KEYS:
        if key not in t:
            raise QuadloadError(f"scenario is missing 'nmpc.{key}'")
    h0 = 1.0 / scenario.rates.position_hz
    horizon = _number(t, "horizon_s", 0.0, 60.0)
    if not horizon > 2 * h0:
        raise QuadloadError(f"scenario 'nmpc.horizon_s' = {horizon:g} is out of range: must be > 2 position-loop periods ({2 * h0:g} s)")
    compile_flag = t.get("compile")
    if not isinstance(compile_flag, bool):
        raise QuadloadError(f"scenario 'nmpc.compile' = {compile_flag!r} must be true or false")
    return NmpcSettings(
        path=_choice(t, "path", PATHS),
        horizon_s=horizon,
        intervals=_number(t, "intervals", 2, 400, low_open=False, integer=True),
        rk4_steps=_number(t, "rk4_steps", 1, 20, low_open=False, integer=True),
        Q=tuple(gains(t, "nmpc", "Q", DESIGN.size)),
        R=tuple(gains(t, "nmpc", "R", 3)),
        max_swing_deg=_number(t, "max_swing_deg", 0.0, 89.0),
        max_thrust_fraction=_number(t, "max_thrust_fraction", 0.0, 1.0),
        box_margin_m=_number(t, "box_margin_m", 0.0, 10.0, low_open=False),
        plan_hold_s=_number(t, "plan_hold_s", 0.0, horizon, low_open=False),
        qp_solver=_choice(t, "qp_solver", QP_SOLVERS, ca.has_conic),
        reference=_choice(t, "reference", ("sqp",) + NLPSOLS, lambda s: s == "sqp" or ca.has_nlpsol(s)),
        tol=_number(t, "tol", 0.0, 1e-3),
        max_iter=_number(t, "max_iter", 1, 1000, low_open=False, integer=True),
        compile=compile_flag,
    )


# --- the problem's Functions -------------------------------------------------------------------

def stage_function(design: DesignModel, rk4_steps: int) -> ca.Function:
    """``nmpc_stage(x, F, h, p, F_max, tilt_slope) -> (rows, d rows / d (x, F))`` for one interval:
    rows = (Phi(x, F, h) by RK4, thrust row, tilt rows) in the :data:`ROWS` layout (SX)."""
    x, F, h = ca.SX.sym("x", DESIGN.size), ca.SX.sym("F", 3), ca.SX.sym("h")
    p, F_max, slope = ca.SX.sym("p", DESIGN_PARAMS.size), ca.SX.sym("F_max"), ca.SX.sym("tilt_slope")
    dt = h / rk4_steps
    xk = x
    for _ in range(rk4_steps):
        k1 = design.f(xk, F, p)
        k2 = design.f(xk + dt / 2 * k1, F, p)
        k3 = design.f(xk + dt / 2 * k2, F, p)
        k4 = design.f(xk + dt * k3, F, p)
        xk = xk + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    # (|F|^2 - F_max^2) / (2 F_max): |F| - F_max to first order near the limit, in newtons
    thrust = (ca.sumsqr(F) - F_max**2) / (2 * F_max)
    tilt = [math.cos(j * 2 * math.pi / N_TILT) * F[0] + math.sin(j * 2 * math.pi / N_TILT) * F[1] - slope * F[2]
            for j in range(N_TILT)]
    rows = ca.vertcat(xk, thrust, *tilt)
    jac = ca.jacobian(rows, ca.vertcat(x, F))
    return ca.Function("nmpc_stage", [x, F, h, p, F_max, slope], [rows, jac],
                       ["x", "F", "h", "p", "F_max", "tilt_slope"], ["rows", "jac"])


def qp_data_function(stage: ca.Function, N: int, name: str) -> ca.Function:
    """``name(w, p) -> (g, J)``: every constraint row (stage order: gap_k = Phi(x_k, F_k) - x_{k+1},
    thrust_k, tilt_k) and its sparse Jacobian d g / d w, assembled from the mapped stage Function
    (MX: the C stays small)."""
    nx, ns = DESIGN.size, STAGE.size
    nw = N * ns + nx
    PL = params_layout(N)
    w, p = ca.MX.sym("w", nw), ca.MX.sym("p", PL.size)
    XU = ca.reshape(w[: N * ns], ns, N)
    X, U, xN = XU[STAGE.x, :], XU[STAGE.F, :], w[N * ns:]
    rows, jac = stage.map(N)(X, U, p[PL.h].T, ca.repmat(p[PL.design], 1, N), ca.repmat(p[PL.F_max], 1, N),
                            ca.repmat(p[PL.tilt_slope], 1, N))
    gaps = rows[ROWS.gap, :] - ca.horzcat(X[:, 1:], xN)
    g = ca.vec(ca.vertcat(gaps, rows[ROWS.size_of("gap"):, :]))
    J = ca.diagcat(*ca.horzsplit(jac, list(range(0, ns * N + 1, ns))))
    J = ca.horzcat(J, ca.MX(N * ROWS.size, nx))
    # the -x_{k+1} of each gap: a constant -1 at (row gap_k[i], column x_{k+1}[i])
    r = [k * ROWS.size + i for k in range(N) for i in range(nx)]
    c = [(k + 1) * ns + i for k in range(N) for i in range(nx)]
    J = J + ca.DM(ca.Sparsity.triplet(N * ROWS.size, nw, r, c), -1.0)
    return ca.Function(name, [w, p], [g, J], ["w", "p"], ["g", "J"])


def rk4_function(design: DesignModel, rk4_steps: int) -> ca.Function:
    """x_{k+1} = Phi(x_k, F_k, h) (the rows' gap part) for rollouts and shifts."""
    x, F, h, p = ca.SX.sym("x", DESIGN.size), ca.SX.sym("F", 3), ca.SX.sym("h"), ca.SX.sym("p", DESIGN_PARAMS.size)
    st = stage_function(design, rk4_steps)
    rows = st(x, F, h, p, 1.0, 1.0)[0]
    return ca.Function("nmpc_rk4", [x, F, h, p], [rows[ROWS.gap]])


# --- the problem: data built once ---------------------------------------------------------------

class NmpcProblem:
    """Grid, Functions (compiled), cost, bounds and shift map of one scenario's OCP.

    ``set_point`` [m], ``k_c`` [m] barrier half-widths, ``inner`` the inner-loop gains (tilt
    limit, minimum F_z), ``dt`` [s] the position-loop period (first interval).
    """

    def __init__(self, settings: NmpcSettings, design: DesignModel, params, set_point, k_c, inner, dt: float,
                 compiler: str | None = None, cache: Path | None = None):
        s = self.settings = settings
        N = self.N = s.intervals
        nx, ns = DESIGN.size, STAGE.size
        self.nw, self.ng = N * ns + nx, N * ROWS.size
        self.dt = float(dt)
        self.h = np.r_[self.dt, np.full(N - 1, (s.horizon_s - self.dt) / (N - 1))]
        self.tau = np.r_[0.0, np.cumsum(self.h)]
        self.k_c = np.asarray(k_c, dtype=float)
        self.box = self.k_c - s.box_margin_m
        self.max_swing = math.radians(s.max_swing_deg)
        self.F_max = s.max_thrust_fraction * 4 * params.thrust_max
        self.F_z_min = float(inner.min_vertical_force)
        self.max_tilt = math.radians(inner.max_tilt_deg)
        self.tilt_slope = math.cos(math.pi / N_TILT) * math.tan(self.max_tilt)
        self.design_p = DesignModel.params_vector(params)
        self.PL = params_layout(N)
        self.p = self.PL.pack(h=self.h, design=self.design_p, F_max=self.F_max, tilt_slope=self.tilt_slope)

        # LQR for the same Q, R at the set point: terminal cost P and the last fallback
        Q, R = np.diag(s.Q), np.diag(s.R)
        self.lqr: LqrDesign = lqr_design(design, params, np.asarray(set_point, float), Q, R)
        self.x_ref, self.F_ref = self.lqr.x_ref, self.lqr.F_ref

        # index arrays into w
        self.ix = np.array([[k * ns + j for j in range(nx)] for k in range(N)] + [[N * ns + j for j in range(nx)]])
        self.iu = np.array([[k * ns + nx + j for j in range(3)] for k in range(N)])

        # Functions: the constraint rows and Jacobian (compiled), RK4 step (rollouts)
        self.stage = stage_function(design, s.rk4_steps)
        name = f"nmpc_qp_data_N{N}_rk{s.rk4_steps}"
        self.qp_data_mx = qp_data_function(self.stage, N, name)
        if s.compile:
            (self.qp_data,), self.compile_info = compile_cached([self.qp_data_mx], name, compiler=compiler, directory=cache)
        else:
            t0 = time.perf_counter()
            self.qp_data = self.qp_data_mx.expand()
            self.compile_info = CompileInfo(False, False, time.perf_counter() - t0, None, "", "nmpc.compile = false")
        self.rk4 = rk4_function(design, s.rk4_steps)
        self.J_sparsity = self.qp_data_mx.sparsity_out(1)

        # cost f(w) = 1/2 (w - w_ref)^T H (w - w_ref)
        w_ref = np.zeros(self.nw)
        for k in range(N + 1):
            w_ref[self.ix[k]] = self.x_ref
        for k in range(N):
            w_ref[self.iu[k]] = self.F_ref
        self.w_ref = w_ref
        rows, cols, vals = [], [], []
        for k in range(N + 1):
            c_k = (self.h[k - 1] if k > 0 else 0.0) / 2 + (self.h[k] / 2 if k < N else 0.0)
            if k < N:
                for j in range(nx):
                    rows.append(self.ix[k][j]); cols.append(self.ix[k][j]); vals.append(2 * c_k * s.Q[j])
                for j in range(3):
                    rows.append(self.iu[k][j]); cols.append(self.iu[k][j]); vals.append(2 * self.h[k] * s.R[j])
            else:
                W = 2 * (self.lqr.P + c_k * Q)
                for i in range(nx):
                    for j in range(nx):
                        rows.append(self.ix[N][i]); cols.append(self.ix[N][j]); vals.append(W[i, j])
        self.H = sp.csc_matrix((vals, (rows, cols)), shape=(self.nw, self.nw))
        self.H_sparsity = ca.Sparsity.triplet(self.nw, self.nw, rows, cols)
        r_nz, c_nz = self.H_sparsity.get_triplet()
        Hd = self.H.toarray()
        self.H_nz = np.array([Hd[i, j] for i, j in zip(r_nz, c_nz)])

        # bounds: x_0 is set to the measurement at each solve
        lbx, ubx = np.full(self.nw, -np.inf), np.full(self.nw, np.inf)
        for k in range(1, N + 1):
            lbx[self.ix[k][DESIGN.R_b]], ubx[self.ix[k][DESIGN.R_b]] = -self.box, self.box
            for f in (DESIGN.alpha, DESIGN.beta):
                lbx[self.ix[k][f]], ubx[self.ix[k][f]] = -self.max_swing, self.max_swing
        for k in range(N):
            lbx[self.iu[k][F_Z]] = self.F_z_min
        self.lbx, self.ubx = lbx, ubx
        lbg, ubg = np.zeros(self.ng), np.zeros(self.ng)
        for k in range(N):
            o = k * ROWS.size
            lbg[o + ROWS.thrust] = -np.inf
            lbg[o + ROWS.tilt.start:o + ROWS.tilt.stop] = -np.inf
        self.lbg, self.ubg = lbg, ubg
        self.shift = self._shift_matrix()

        # J as scipy CSC (for J^T lambda): same pattern as the compiled output
        self._J_colptr = np.array(self.J_sparsity.colind())
        self._J_row = np.array(self.J_sparsity.row())

    # -- helpers ---------------------------------------------------------------------------------

    def _shift_matrix(self) -> sp.csr_matrix:
        """w_new = S w_old: the plan moved on by one control period h_0. States: linear interpolation
        in time (x_0 new = x_1 old exactly); inputs: the one in force at the new interval's start;
        past the end, the last node / input is held."""
        N, tau = self.N, self.tau
        rows, cols, vals = [], [], []
        for k in range(N + 1):
            t = min(tau[k] + self.dt, tau[-1])
            j = min(int(np.searchsorted(tau, t, side="right")) - 1, N - 1)
            theta = (t - tau[j]) / (tau[j + 1] - tau[j])
            for i in range(DESIGN.size):
                for col, wgt in ((self.ix[j][i], 1 - theta), (self.ix[j + 1][i], theta)):
                    if wgt > 1e-15:
                        rows.append(self.ix[k][i]); cols.append(col); vals.append(wgt)
        for k in range(N):
            t = tau[k] + self.dt + 1e-12
            j = min(int(np.searchsorted(tau, t, side="right")) - 1, N - 1)
            for i in range(3):
                rows.append(self.iu[k][i]); cols.append(self.iu[j][i]); vals.append(1.0)
        return sp.csr_matrix((vals, (rows, cols)), shape=(self.nw, self.nw))

    def J_matrix(self, J_nz: np.ndarray) -> sp.csc_matrix:
        return sp.csc_matrix((J_nz, self._J_row, self._J_colptr), shape=(self.ng, self.nw))

    def lqr_force(self, x: np.ndarray) -> np.ndarray:
        return self.F_ref - self.lqr.K @ (x - self.x_ref)

    def rollout(self, x0: np.ndarray) -> np.ndarray:
        """A warm start from nothing: the LQR on the design model over the grid (RK4)."""
        w = np.zeros(self.nw)
        x = np.asarray(x0, float).copy()
        for k in range(self.N):
            F = self.lqr_force(x)
            w[self.ix[k]], w[self.iu[k]] = x, F
            x = np.asarray(self.rk4(x, F, self.h[k], self.design_p)).ravel()
        w[self.ix[self.N]] = x
        return w

    def cost(self, w: np.ndarray) -> float:
        d = w - self.w_ref
        return 0.5 * float(d @ (self.H @ d))

    def state_violation(self, x: np.ndarray, tol: float = 1e-9) -> str | None:
        """Which hard constraint the state x violates (None if none)."""
        R_b = x[DESIGN.R_b]
        for i, axis in enumerate("xyz"):
            if abs(R_b[i]) > self.box[i] + tol:
                return f"|{axis}| = {abs(R_b[i]):.4f} m > k_c,{axis} - nmpc.box_margin_m = {self.box[i]:g} m"
        for f, name in ((DESIGN.alpha, "alpha"), (DESIGN.beta, "beta")):
            if abs(x[f]) > self.max_swing + tol:
                return f"|{name}| = {math.degrees(abs(x[f])):.2f} deg > nmpc.max_swing_deg = {self.settings.max_swing_deg:g} deg"
        return None

    def split(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(X (N+1, 10), F (N, 3)) of a decision vector."""
        return w[self.ix], w[self.iu]


# --- solvers ------------------------------------------------------------------------------------

def _qp_options(problem: NmpcProblem, solver: str, tight: bool) -> dict:
    """QP solver options: ``tight`` for the converged reference (and the first step), else the
    real-time setting."""
    if solver == "hpipm":
        N = problem.N
        tol = 1e-9 if tight else 1e-6
        # HPIPM boxes every variable; CasADi replaces an infinite bound by ``inf``. At its default
        # (1e8) the interior point does not converge; no step here comes near 1e3 (m, m/s, rad, N).
        return {"error_on_fail": False, "inf": 1e3, "N": N, "nx": [DESIGN.size] * (N + 1), "nu": [3] * N + [0],
                "ng": [ROWS.size - ROWS.size_of("gap")] * N + [0],
                "hpipm": {"mode": "robust" if tight else "speed", "iter_max": 100 if tight else 30,
                          "res_g_max": tol, "res_b_max": tol, "res_d_max": tol, "res_m_max": tol}}
    return {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False,
            "max_iter": 1000}


class _Qp:
    """One QP solver configuration called through a preallocated buffer on shared arrays."""

    def __init__(self, problem: NmpcProblem, solver: str, tight: bool, q: dict, r: dict):
        conic = ca.conic("nmpc_qp_tight" if tight else "nmpc_qp", solver, {"h": problem.H_sparsity, "a": problem.J_sparsity},
                         _qp_options(problem, solver, tight))
        # called through an MX wrapper: HPIPM's own buffer evaluation (CasADi 3.8.2) writes its
        # outputs on the first call only
        ins = [ca.MX.sym(n, conic.sparsity_in(i)) for i, n in enumerate(conic.name_in())]
        self.function = ca.Function(conic.name() + "_call", ins, conic.call(ins), conic.name_in(), conic.name_out())
        self.buffer, self.eval = self.function.buffer()
        for i, name in enumerate(self.function.name_in()):
            if name in q:
                self.buffer.set_arg(i, memoryview(q[name]))
        for i, name in enumerate(self.function.name_out()):
            if name in r:
                self.buffer.set_res(i, memoryview(r[name]))
        # accepted violation of the QP's own (linearised) constraints when re-checking its answer
        self.check_tol = 1e-7 if tight else 1e-4

    def success(self) -> bool:
        return bool(self.buffer.stats().get("success", False))


class SqpSolver:
    """Gauss-Newton SQP on the problem through preallocated CasADi buffers.

    The cost Hessian is the constant H of :class:`NmpcProblem` (Gauss-Newton: the constraints'
    curvature is left out, so every QP is convex). ``iterate`` linearises at ``self.w`` (x_0 set to
    the measurement), solves the QP for the step and takes it in full, ``max_iter`` times or until
    the KKT residuals are <= tol. Two QP configurations: ``tight`` (converged solves) and the fast
    real-time one. Every QP answer is re-checked against its own constraints.
    """

    def __init__(self, problem: NmpcProblem, qp_solver: str, real_time: bool):
        pb = self.problem = problem
        self.w = np.zeros(pb.nw)
        self._p = pb.p.copy()
        self.g = np.zeros(pb.ng)
        self.J_nz = np.zeros(pb.J_sparsity.nnz())
        b, self._lin = pb.qp_data.buffer()
        b.set_arg(0, memoryview(self.w)); b.set_arg(1, memoryview(self._p))
        b.set_res(0, memoryview(self.g)); b.set_res(1, memoryview(self.J_nz))
        self._lin_buf = b
        n, m = pb.nw, pb.ng
        self.q = {"h": pb.H_nz.copy(), "g": np.zeros(n), "a": self.J_nz, "lba": np.zeros(m), "uba": np.zeros(m),
                  "lbx": np.zeros(n), "ubx": np.zeros(n)}
        self.r = {"x": np.zeros(n), "lam_a": np.zeros(m), "lam_x": np.zeros(n)}
        self.tight = _Qp(pb, qp_solver, True, self.q, self.r)
        self.fast = _Qp(pb, qp_solver, False, self.q, self.r) if real_time else self.tight
        self.lbx, self.ubx = pb.lbx.copy(), pb.ubx.copy()
        self.iterations = 0
        self.kkt = (math.inf, math.inf)
        self.qp_violation = 0.0

    def linearise(self) -> None:
        self._lin()

    def residuals(self) -> tuple[float, float]:
        """(primal, dual) KKT residuals at self.w with the last QP's multipliers (needs linearise()):
        max constraint violation, and |grad f + J^T lam_g + lam_x|_inf."""
        pb, w, g = self.problem, self.w, self.g
        primal = max(float(np.max(np.maximum(pb.lbg - g, g - pb.ubg), initial=0.0)),
                     float(np.max(np.maximum(self.lbx - w, w - self.ubx), initial=0.0)))
        grad = pb.H @ (w - pb.w_ref) + pb.J_matrix(self.J_nz).T @ self.r["lam_a"] + self.r["lam_x"]
        return primal, float(np.max(np.abs(grad)))

    def step(self, qp: _Qp) -> bool:
        """Solve the QP at the current linearisation and take the full step; False if the QP failed
        (solver status, non-finite answer, or an answer that violates the QP's constraints)."""
        pb, q, w = self.problem, self.q, self.w
        q["g"][:] = pb.H @ (w - pb.w_ref)
        np.subtract(pb.lbg, self.g, out=q["lba"])
        np.subtract(pb.ubg, self.g, out=q["uba"])
        np.subtract(self.lbx, w, out=q["lbx"])
        np.subtract(self.ubx, w, out=q["ubx"])
        qp.eval()
        dw = self.r["x"]
        if not (qp.success() and math.isfinite(float(dw.sum()))):
            return False
        Adw = pb.J_matrix(self.J_nz) @ dw
        self.qp_violation = max(float(np.max(np.maximum(q["lba"] - Adw, Adw - q["uba"]))),
                                float(np.max(np.maximum(q["lbx"] - dw, dw - q["ubx"]))), 0.0)
        if self.qp_violation > qp.check_tol:
            return False
        w += dw
        return True

    def iterate(self, x_meas: np.ndarray, max_iter: int, tol: float | None) -> NmpcStatus:
        """SQP iterations from self.w with x_0 = x_meas. ``tol`` None: one real-time iteration
        (fast QP); else up to ``max_iter`` iterations (tight QP) until the KKT residuals <= tol."""
        pb = self.problem
        x0 = pb.ix[0]
        self.w[x0] = x_meas
        self.lbx[x0] = x_meas
        self.ubx[x0] = x_meas
        self.iterations = 0
        if tol is None:
            self.linearise()
            ok = self.step(self.fast)
            self.iterations = 1
            return NmpcStatus.SOLVED if ok else NmpcStatus.QP_FAILED
        for _ in range(max_iter + 1):
            self.linearise()
            if self.iterations > 0:
                self.kkt = self.residuals()
                if self.kkt[0] <= tol and self.kkt[1] <= tol:
                    return NmpcStatus.SOLVED
                if self.iterations == max_iter:
                    break
            if not self.step(self.tight):
                return NmpcStatus.QP_FAILED
            self.iterations += 1
        return NmpcStatus.NOT_CONVERGED


class NlpsolSolver:
    """The reference through CasADi's nlpsol (IPOPT or sqpmethod) on the same NLP (SX-expanded)."""

    def __init__(self, problem: NmpcProblem, plugin: str, tol: float, max_iter: int):
        pb = self.problem = problem
        w = ca.MX.sym("w", pb.nw)
        g = pb.qp_data_mx(w, ca.DM(pb.p))[0]
        d = w - ca.DM(pb.w_ref)
        H = ca.DM(pb.H_sparsity, pb.H_nz)
        f = 0.5 * ca.bilin(H, d, d)
        if plugin == "ipopt":
            opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False, "ipopt.tol": tol,
                    "ipopt.constr_viol_tol": tol, "ipopt.max_iter": max_iter}
        else:
            opts = {"qpsol": "qrqp", "qpsol_options": {"print_iter": False, "print_header": False, "error_on_fail": False},
                    "convexify_strategy": "none", "print_time": False, "print_header": False, "print_iteration": False,
                    "print_status": False, "tol_pr": tol, "tol_du": tol, "max_iter": max_iter}
        opts["expand"] = True
        self.solver = ca.nlpsol("nmpc_reference", plugin, {"x": w, "f": f, "g": g}, opts)
        self.w = np.zeros(pb.nw)
        self.lam_g, self.lam_x = np.zeros(pb.ng), np.zeros(pb.nw)
        self.lbx, self.ubx = pb.lbx.copy(), pb.ubx.copy()
        self.iterations = 0

    def iterate(self, x_meas: np.ndarray, max_iter: int, tol: float | None) -> NmpcStatus:
        pb = self.problem
        x0 = pb.ix[0]
        self.w[x0] = x_meas
        self.lbx[x0] = x_meas
        self.ubx[x0] = x_meas
        r = self.solver(x0=self.w, lbx=self.lbx, ubx=self.ubx, lbg=pb.lbg, ubg=pb.ubg, lam_x0=self.lam_x, lam_g0=self.lam_g)
        st = self.solver.stats()
        self.iterations = int(st.get("iter_count", 0))
        w = np.asarray(r["x"]).ravel()
        if not (st.get("success", False) and np.all(np.isfinite(w))):
            return NmpcStatus.NOT_CONVERGED
        self.w[:] = w
        self.lam_g[:] = np.asarray(r["lam_g"]).ravel()
        self.lam_x[:] = np.asarray(r["lam_x"]).ravel()
        return NmpcStatus.SOLVED


# --- the controller -----------------------------------------------------------------------------

class NmpcController:
    """The NMPC as a :class:`toolkit.simulate.Controller` (``path`` 'rti' or 'reference')."""

    def __init__(self, problem: NmpcProblem, path: str, name: str = "nmpc"):
        s = problem.settings
        if path not in PATHS:
            raise QuadloadError(f"NMPC path '{path}' is not available; valid: {', '.join(PATHS)}")
        self.name, self.path, self.problem = name, path, problem
        self.signal_names = SIGNALS
        t0 = time.perf_counter()
        if path == "reference" and s.reference != "sqp":
            self.solver = NlpsolSolver(problem, s.reference, s.tol, s.max_iter)
        else:
            self.solver = SqpSolver(problem, s.qp_solver, real_time=path == "rti")
        self.solver_setup_s = time.perf_counter() - t0
        self._x = np.zeros(DESIGN.size)
        self.reset()

    def reset(self) -> None:
        self._started = False
        self._have_plan = False
        self._plan_age = 0.0
        self._sig = np.zeros(len(SIGNALS))
        self.failures = 0
        self.counts = {s.name: 0 for s in NmpcStatus}
        self.fallbacks = {f.name: 0 for f in Fallback}
        self._last_warm = np.zeros(self.problem.nw)

    @property
    def plan(self) -> tuple[np.ndarray, np.ndarray]:
        """The current plan (X (N+1, 10), F (N, 3)) on the problem's grid, starting now."""
        return self.problem.split(self.solver.w.copy())

    def _observe(self, obs: np.ndarray) -> np.ndarray:
        x = self._x
        x[DESIGN.R_b] = obs[OBS.R_b]
        x[DESIGN.alpha], x[DESIGN.beta] = obs[OBS.alpha], obs[OBS.beta]
        x[DESIGN.R_b_dot] = obs[OBS.R_b_dot]
        x[DESIGN.alpha_dot], x[DESIGN.beta_dot] = obs[OBS.alpha_dot], obs[OBS.beta_dot]
        return x

    def solve(self, x: np.ndarray) -> tuple[NmpcStatus, np.ndarray]:
        """One control step's solve from design state x: (status, F). Updates the warm start."""
        pb, s, solver = self.problem, self.problem.settings, self.solver
        if self._have_plan:
            solver.w[:] = pb.shift @ solver.w
        else:  # the first step, or after the LQR took over: restart from an LQR rollout
            solver.w[:] = pb.rollout(x)
        self._last_warm[:] = solver.w
        if self.path == "reference" or not self._started:
            status = solver.iterate(x, s.max_iter, s.tol)
        else:
            status = solver.iterate(x, 1, None)
        if status is not NmpcStatus.SOLVED and pb.state_violation(x) is not None:
            status = NmpcStatus.INFEASIBLE_STATE
        return status, solver.w[pb.iu[0]].copy()

    def __call__(self, t: float, obs: np.ndarray) -> np.ndarray:
        pb = self.problem
        x = self._observe(obs)
        t0 = time.perf_counter()
        status, F = self.solve(x)
        solve_time = time.perf_counter() - t0
        fallback = Fallback.NONE
        if status is NmpcStatus.SOLVED:
            self._have_plan, self._plan_age = True, 0.0
        elif not self._started:
            why = pb.state_violation(x)
            detail = (f"the initial state is infeasible ({why})" if why else
                      f"no plan from the initial state ({status.name} after {self.solver.iterations} iterations)")
            raise ControllerStop(ExitStatus.SOLVER_FAILED, f"NMPC ({self.path}): {detail}")
        else:
            self.failures += 1
            self._plan_age += pb.dt
            # the failed iterate is discarded; the shifted plan stays the warm start
            self.solver.w[:] = self._last_warm
            # the last plan, open loop, only briefly and only while its premise holds: a state
            # outside the constraint set is not on any plan, so the LQR (feedback) takes over
            if (self._have_plan and status is not NmpcStatus.INFEASIBLE_STATE
                    and self._plan_age < min(pb.settings.plan_hold_s, pb.tau[-1] - pb.dt) + 1e-12):
                fallback, F = Fallback.PLAN, self._last_warm[pb.iu[0]].copy()
            else:
                self._have_plan = False
                fallback, F = Fallback.LQR, pb.lqr_force(x)
        self._started = True
        self.counts[status.name] += 1
        self.fallbacks[fallback.name] += 1
        self._sig[:] = (int(status), int(fallback), solve_time, self.solver.iterations, self.failures,
                        self.fallbacks["PLAN"], self.fallbacks["LQR"])
        return F

    def signals(self) -> np.ndarray:
        return self._sig.copy()


# --- construction from a scenario ---------------------------------------------------------------

def check_feasible_setup(problem: NmpcProblem, scenario, params) -> None:
    """Constraints that exclude the set point or the initial state: a QuadloadError before running."""
    s = problem.settings
    R_d = np.asarray(scenario.task.set_point, float)
    for i, axis in enumerate("xyz"):
        if not abs(R_d[i]) < problem.box[i]:
            raise QuadloadError(
                f"the NMPC's box excludes the set point: |task.set_point[{i}]| = {abs(R_d[i]):g} m must be < "
                f"task.k_c[{i}] - nmpc.box_margin_m = {problem.box[i]:g} m")
    hover = params.total_mass * params.gravity
    if not hover < problem.F_max:
        raise QuadloadError(
            f"the NMPC's thrust limit excludes hover at the set point: nmpc.max_thrust_fraction = {s.max_thrust_fraction:g} "
            f"gives |F| <= {problem.F_max:.3f} N < (M + m) g = {hover:.3f} N; it must be > {hover / (4 * params.thrust_max):.4f}")
    if not problem.F_z_min < hover:
        raise QuadloadError(
            f"the NMPC's constraints exclude hover: inner_loop.min_vertical_force = {problem.F_z_min:g} N must be < (M + m) g = {hover:.3f} N")
    ini = scenario.initial
    for i, axis in enumerate("xyz"):
        if not abs(ini.quad_position[i]) < problem.box[i]:
            raise QuadloadError(
                f"infeasible initial state for the NMPC: |initial.quad_position[{i}]| = {abs(ini.quad_position[i]):g} m must be < "
                f"task.k_c[{i}] - nmpc.box_margin_m = {problem.box[i]:g} m")
    for k, name in enumerate(("alpha", "beta")):
        if not abs(ini.swing[k]) <= problem.max_swing:
            raise QuadloadError(
                f"infeasible initial state for the NMPC: |initial.swing[{k}]| ({name}) = {math.degrees(abs(ini.swing[k])):.2f} deg "
                f"exceeds nmpc.max_swing_deg = {s.max_swing_deg:g} deg")


def build_problem(scenario, system, settings: NmpcSettings | None = None, compiler: str | None = None,
                  cache: Path | None = None) -> NmpcProblem:
    """The scenario's OCP (``compiler``, ``cache``: see toolkit.codegen; default $QUADLOAD_CACHE or
    <repo>/.cache/quadload), checked against the set point and initial state."""
    settings = settings or nmpc_settings(scenario)
    pb = NmpcProblem(settings, system.design, system.params, scenario.task.set_point, scenario.task.k_c,
                     scenario.inner, 1.0 / scenario.rates.position_hz, compiler=compiler, cache=cache)
    check_feasible_setup(pb, scenario, system.params)
    return pb


def make_nmpc(scenario, system, path: str | None = None, problem: NmpcProblem | None = None) -> NmpcController:
    """The 'nmpc' controller: the [nmpc] table's ``path`` unless ``path`` is given."""
    pb = problem or build_problem(scenario, system)
    path = path or pb.settings.path
    return NmpcController(pb, path, name="nmpc" if path == pb.settings.path else f"nmpc_{path}")
