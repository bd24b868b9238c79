"""The NMPC's optimal control problem: grid, Functions (compiled), cost, bounds and shift map,
built once per scenario (see :mod:`toolkit.laws.nmpc` for the formulation)."""

from __future__ import annotations

import math
import time
from pathlib import Path

import casadi as ca
import numpy as np
import scipy.sparse as sp

from toolkit.codegen import Artifact, compile_cached
from toolkit.laws.lqr import LqrDesign, lqr_design
from toolkit.laws.nmpc.settings import NmpcSettings
from toolkit.model.design import DesignModel
from toolkit.model.kinematics import swing_of_acceleration
from toolkit.model.layouts import DESIGN, DESIGN_PARAMS, Layout
from toolkit.model.reference import REFERENCE

N_TILT = 8  # facets of the tilt pyramid
F_Z = 2  # F = (F_x, F_y, F_z) [N, world frame]: index of the vertical component
STAGE = Layout("nmpc_stage_vars", [("x", DESIGN.size), ("F", 3)])  # one stage's decision variables
ROWS = Layout("nmpc_stage_rows", [("gap", DESIGN.size), ("thrust", 1), ("tilt", N_TILT)])  # one stage's constraints
# the state constraints at nodes 1..N (soft or hard): |R_b,i| <= k_c,i - box_margin, |alpha|, |beta| <= max_swing;
# the first five entries of the DESIGN state, in this order
BOXED = Layout("nmpc_boxed_states", [("R_b", 3), ("alpha", 1), ("beta", 1)])
BOXED_INDEX = np.r_[np.arange(DESIGN.size)[DESIGN.R_b], DESIGN.alpha, DESIGN.beta]
assert np.array_equal(BOXED_INDEX, np.arange(BOXED.size))  # contiguous at the start of x: HPIPM boxes x[0:5]
N_INPUT_ROWS = ROWS.size - ROWS.size_of("gap")  # thrust and tilt rows per stage (on F only)


def params_layout(N: int) -> Layout:
    """The compiled Functions' parameter vector: interval lengths, design params, limits."""
    return Layout("nmpc_params", [("h", N), ("design", DESIGN_PARAMS.size), ("F_max", 1), ("tilt_slope", 1)])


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
    # cse: the rows and the Jacobian share subexpressions the graph holds twice; merging them
    # leaves every remaining operation as it was (same results, to the bit) and removes 12 % of
    # the stage's instructions (10,087 -> 8,871 at rk4_steps = 3): 12 % less work on CasADi's
    # virtual machine (nmpc.compile = false); compiled, gcc had merged most of them (1 % faster)
    return ca.Function("nmpc_stage", [x, F, h, p, F_max, slope], [rows, jac],
                       ["x", "F", "h", "p", "F_max", "tilt_slope"], ["rows", "jac"], {"cse": True})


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


def ocp_data_function(stage: ca.Function, N: int, name: str) -> ca.Function:
    """``name(w, p) -> (A, B, b, D, ug)``: the QP's stage blocks in HPIPM's layout, every output
    dense and column-major so stage k's block is contiguous: A_k = d Phi_k / d x_k for k = 1..N-1
    (10 x 10(N-1); x_0 is fixed, so stage 0 has no state), B_k = d Phi_k / d F_k (10 x 3N), the gaps
    b_k = Phi(x_k, F_k) - x_{k+1} (10 x N), D_k = d (thrust, tilt)_k / d F_k (9 x 3N) and
    ug_k = -(thrust, tilt)_k (9 x N): the linearised rows read D_k dF_k <= ug_k."""
    nx, ns = DESIGN.size, STAGE.size
    PL = params_layout(N)
    w, p = ca.MX.sym("w", N * ns + nx), ca.MX.sym("p", PL.size)
    XU = ca.reshape(w[: N * ns], ns, N)
    X, U, xN = XU[STAGE.x, :], XU[STAGE.F, :], w[N * ns:]
    rows, jac = stage.map(N)(X, U, p[PL.h].T, ca.repmat(p[PL.design], 1, N), ca.repmat(p[PL.F_max], 1, N),
                            ca.repmat(p[PL.tilt_slope], 1, N))
    gap = rows[ROWS.gap, :] - ca.horzcat(X[:, 1:], xN)
    ug = -rows[ROWS.size_of("gap"):, :]
    cols_x = [k * ns + j for k in range(1, N) for j in range(nx)]
    cols_F = [k * ns + nx + j for k in range(N) for j in range(3)]
    gap_rows, input_rows = list(range(nx)), list(range(nx, ROWS.size))
    A = ca.densify(jac[gap_rows, cols_x])
    B = ca.densify(jac[gap_rows, cols_F])
    D = ca.densify(jac[input_rows, cols_F])
    return ca.Function(name, [w, p], [A, B, gap, D, ug], ["w", "p"], ["A", "B", "b", "D", "ug"])


CHECK_INPUTS = ("A", "B", "b", "D", "ug", "lbx", "ubx", "lbu", "sl", "su", "Q", "R", "dw", "grad", "pi",
                "lam_lb", "lam_ub", "lam_lg", "lam_ug")


def _stage_check() -> ca.Function:
    """Stage k's part of the QP re-check (SX): the dynamics defect into node k+1, the input rows,
    F_z's bound and the input stationarity; and A_k^T pi_k for node k's state stationarity."""
    nx, nu, ng = DESIGN.size, 3, N_INPUT_ROWS
    x, u, x1, A, B, b = (ca.SX.sym(n, m) for n, m in (("x", nx), ("u", nu), ("x1", nx), ("A", nx * nx), ("B", nx * nu), ("b", nx)))
    D, ug, lbu, R, gu, pi = (ca.SX.sym(n, m) for n, m in (("D", ng * nu), ("ug", ng), ("lbu", 1), ("R", nu * nu), ("gu", nu), ("pi", nx)))
    lam_fz, lam_g = ca.SX.sym("lam_fz"), ca.SX.sym("lam_g", ng)
    ins = [x, u, x1, A, B, b, D, ug, lbu, R, gu, pi, lam_fz, lam_g]
    A, B, D, R = ca.reshape(A, nx, nx), ca.reshape(B, nx, nu), ca.reshape(D, ng, nu), ca.reshape(R, nu, nu)
    primal = ca.vertcat(ca.fabs(x1 - b - ca.mtimes(A, x) - ca.mtimes(B, u)), ca.mtimes(D, u) - ug, lbu - u[F_Z])
    r_u = gu + ca.mtimes(R, u) + ca.mtimes(B.T, pi) + ca.mtimes(D.T, lam_g)
    r_u[F_Z] += lam_fz
    return ca.Function("nmpc_stage_check", ins, [ca.mmax(primal), ca.mmax(ca.fabs(r_u)), ca.mtimes(A.T, pi)])


def _node_check() -> ca.Function:
    """Node k's part (k = 1..N): the boxes beyond their slacks, and the state stationarity."""
    nx, nb = DESIGN.size, BOXED.size
    x, gx, Q, pi_prev, ATpi = (ca.SX.sym(n, m) for n, m in (("x", nx), ("gx", nx), ("Q", nx * nx), ("pi_prev", nx), ("ATpi", nx)))
    lam_box, lbx, ubx, sl, su = (ca.SX.sym(n, nb) for n in ("lam_box", "lbx", "ubx", "sl", "su"))
    y = x[:nb]
    primal = ca.vertcat(lbx - sl - y, y - ubx - su, -sl, -su)
    r_x = gx + ca.mtimes(ca.reshape(Q, nx, nx), x) + ATpi - pi_prev
    r_x[:nb] += lam_box
    ins = [x, gx, Q, pi_prev, ATpi, lam_box, lbx, ubx, sl, su]
    return ca.Function("nmpc_node_check", ins, [ca.mmax(primal), ca.mmax(ca.fabs(r_x))])


def qp_check_function(N: int, name: str) -> ca.Function:
    """``name(A, B, b, D, ug, lbx, ubx, lbu, sl, su, Q, R, dw, grad, pi, lam_*) -> (primal, dual)``:
    the residuals of HPIPM's answer (delta form, the layout of :class:`toolkit.laws.nmpc.ocp_sqp.OcpSqp`)
    against its QP, computed from the QP's data, not by the solver:

    * primal: max over the dynamics defects |dx_{k+1} - A_k dx_k - B_k dF_k - b_k|, the boxes'
      violations beyond their slacks (lbx - sl <= dx_box <= ubx + su; sl, su >= 0), F_z's bound and
      the input rows D_k dF_k <= ug_k;
    * dual: |d L / d (dF, dx)|_inf of HPIPM's Lagrangian f - pi_k^T (x_{k+1} - A_k x_k - B_k u_k - b_k)
      - lam_lb^T (box - lb) - lam_ub^T (ub - box) - lam_lg^T (D u - lg) - lam_ug^T (ug - D u), with
      grad f = grad + H dw.

    With dw = 0 and the data linearised at the new iterate these are the NLP's KKT residuals.
    Per-stage SX Functions mapped over the horizon (MX): the C stays small."""
    nx, nu, nb, ng, ns = DESIGN.size, 3, BOXED.size, N_INPUT_ROWS, STAGE.size
    nw = N * ns + nx
    nbk = [1] + [1 + nb] * (N - 1) + [nb]  # stage boxes: F_z (k < N), then the boxed states (k >= 1)
    sizes = {"A": nx * nx * (N - 1), "B": nx * nu * N, "b": nx * N, "D": ng * nu * N, "ug": ng * N, "lbx": nb * N,
             "ubx": nb * N, "lbu": N, "sl": nb * N, "su": nb * N, "Q": nx * nx * N, "R": nu * nu * N, "dw": nw,
             "grad": nw, "pi": nx * N, "lam_lb": sum(nbk), "lam_ub": sum(nbk), "lam_lg": ng * N, "lam_ug": ng * N}
    v = {k: ca.MX.sym(k, sizes[k]) for k in CHECK_INPUTS}
    cols = lambda name, rows: ca.reshape(v[name], rows, N)  # noqa: E731 (one column per stage or node)
    XU, G = ca.reshape(v["dw"][:N * ns], ns, N), ca.reshape(v["grad"][:N * ns], ns, N)
    X = ca.horzcat(XU[:nx, :], v["dw"][N * ns:])  # nodes 0..N
    GX = ca.horzcat(G[:nx, 1:], v["grad"][N * ns:])  # nodes 1..N
    off = np.r_[0, np.cumsum(nbk)]
    lam_b = v["lam_ub"] - v["lam_lb"]
    lam_fz = ca.reshape(lam_b[[int(off[k]) for k in range(N)]], 1, N)
    lam_box = ca.reshape(lam_b[[int(off[k]) + (1 if k < N else 0) + j for k in range(1, N + 1) for j in range(nb)]], nb, N)
    A = ca.horzcat(ca.MX(nx * nx, 1), ca.reshape(v["A"], nx * nx, N - 1))  # stage 0 has no state
    sp, su_, ATpi = _stage_check().map(N)(
        X[:, :N], XU[nx:, :], X[:, 1:], A, cols("B", nx * nu), cols("b", nx), cols("D", ng * nu), cols("ug", ng),
        cols("lbu", 1), cols("R", nu * nu), G[nx:, :], cols("pi", nx), lam_fz, ca.reshape(v["lam_ug"] - v["lam_lg"], ng, N))
    np_, nd = _node_check().map(N)(
        X[:, 1:], GX, cols("Q", nx * nx), cols("pi", nx), ca.horzcat(ATpi[:, 1:], ca.MX(nx, 1)), lam_box,
        cols("lbx", nb), cols("ubx", nb), cols("sl", nb), cols("su", nb))
    out = [ca.fmax(ca.fmax(ca.mmax(sp), ca.mmax(np_)), 0.0), ca.fmax(ca.mmax(su_), ca.mmax(nd))]
    return ca.Function(name, [v[k] for k in CHECK_INPUTS], out, list(CHECK_INPUTS), ["primal", "dual"])


LQ_INPUTS = ("A", "B", "b", "Q", "R", "grad", "D", "ug", "lbu", "lbx", "ubx")


def _chol_solve(H: ca.SX, rhs: ca.SX) -> ca.SX:
    """H^-1 rhs for a small symmetric positive definite H (SX): Cholesky H = L L^T written out,
    then the two triangular solves (no pivoting needed: H = R + B^T P B is positive definite)."""
    n = H.shape[0]
    L = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            s = H[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), ca.SX(0))
            L[i][j] = ca.sqrt(s) if i == j else s / L[j][j]
    y = [None] * n
    for i in range(n):  # L y = rhs
        y[i] = (rhs[i, :] - sum((L[i][k] * y[k] for k in range(i)), ca.SX.zeros(1, rhs.shape[1]))) / L[i][i]
    x = [None] * n
    for i in reversed(range(n)):  # L^T x = y
        x[i] = (y[i] - sum((L[k][i] * x[k] for k in range(i + 1, n)), ca.SX.zeros(1, rhs.shape[1]))) / L[i][i]
    return ca.vertcat(*x)


def _lq_stage_backward(first: bool, A_pattern: ca.Sparsity) -> ca.Function:
    """One backward Riccati step (SX) of the equality-constrained LQ problem: from the cost-to-go
    1/2 x^T P x + p^T x of node k+1 to stage k's feedback u_k = K x_k + kff and node k's cost-to-go
    (``first``: stage 0, which has no state: only kff). A's entries outside ``A_pattern`` (the
    stage Jacobian's structural zeros: 51 of 100) are left out of the products."""
    nx, nu = DESIGN.size, 3
    P, p, A, B, b = (ca.SX.sym(n, m) for n, m in (("P", nx * nx), ("p", nx), ("A", nx * nx), ("B", nx * nu), ("b", nx)))
    Q, R, q, r = (ca.SX.sym(n, m) for n, m in (("Q", nx * nx), ("R", nu * nu), ("q", nx), ("r", nu)))
    Pm, Bm, Rm = ca.reshape(P, nx, nx), ca.reshape(B, nx, nu), ca.reshape(R, nu, nu)
    PB = ca.mtimes(Pm, Bm)
    Huu = Rm + ca.mtimes(Bm.T, PB)
    Huu = (Huu + Huu.T) / 2
    Pb_p = ca.mtimes(Pm, b) + p  # the cost-to-go's gradient at x_{k+1} = b
    hu = r + ca.mtimes(Bm.T, Pb_p)
    if first:
        kff = -_chol_solve(Huu, hu)
        return ca.Function("nmpc_lq_back0", [P, p, B, b, R, r], [kff])
    Am = ca.project(ca.reshape(A, nx, nx), A_pattern)
    Hux = ca.mtimes(PB.T, Am)
    Kk = -_chol_solve(Huu, ca.horzcat(Hux, hu))
    K, kff = Kk[:, :nx], Kk[:, nx]
    Pn = ca.reshape(Q, nx, nx) + ca.mtimes(Am.T, ca.mtimes(Pm, Am)) + ca.mtimes(Hux.T, K)
    Pn = (Pn + Pn.T) / 2
    pn = q + ca.mtimes(Am.T, Pb_p) + ca.mtimes(Hux.T, kff)
    return ca.Function("nmpc_lq_back", [P, p, A, B, b, Q, R, q, r], [ca.vec(Pn), pn, ca.vec(K), kff])


def _lq_stage_forward(A_pattern: ca.Sparsity) -> ca.Function:
    """One forward step (SX): u_k = K x_k + kff, x_{k+1} = A x_k + B u_k + b and the dynamics'
    multiplier pi_k = P_{k+1} x_{k+1} + p_{k+1} (the cost-to-go's gradient at x_{k+1})."""
    nx, nu = DESIGN.size, 3
    x, K, kff, A, B, b, P, p = (ca.SX.sym(n, m) for n, m in (("x", nx), ("K", nu * nx), ("kff", nu), ("A", nx * nx),
                                                            ("B", nx * nu), ("b", nx), ("P", nx * nx), ("p", nx)))
    u = ca.mtimes(ca.reshape(K, nu, nx), x) + kff
    x1 = ca.mtimes(ca.project(ca.reshape(A, nx, nx), A_pattern), x) + ca.mtimes(ca.reshape(B, nx, nu), u) + b
    pi = ca.mtimes(ca.reshape(P, nx, nx), x1) + p
    return ca.Function("nmpc_lq_fwd", [x, K, kff, A, B, b, P, p], [u, x1, pi])


def lq_function(stage: ca.Function, N: int, name: str) -> ca.Function:
    """``name(A, B, b, Q, R, grad, D, ug, lbu, lbx, ubx) -> (dw, pi, t, margin)``: the real-time
    QP (the layout of :class:`toolkit.laws.nmpc.ocp_sqp.OcpSqp`, delta form) without its
    inequalities, solved exactly by a Riccati recursion: min sum 1/2 dw^T H dw + grad^T dw s.t. the
    linearised dynamics, dx_0 = 0. ``dw``: its solution in w's order; ``pi`` (10 N): the dynamics'
    multipliers in HPIPM's sign (stationarity: H dw + grad - J_dyn^T pi = 0); ``t`` (20 N): every
    inequality's margin at dw, >= 0 where it holds: F_z - lbu (N), ug - D dF (9 N), y - lbx (5 N),
    ubx - y (5 N; y the boxed states of nodes 1..N, units of each constraint); ``margin``: min(t).
    When margin > 0 every inequality is inactive, so (dw, pi) with zero inequality multipliers
    (and zero slacks, slack-bound multipliers at their L1 weights) is the QP's KKT point.
    Per-stage SX Functions called along the horizon (MX): the C stays small."""
    nx, nu, nb, ng, ns = DESIGN.size, 3, BOXED.size, N_INPUT_ROWS, STAGE.size
    nw = N * ns + nx
    sizes = {"A": nx * nx * (N - 1), "B": nx * nu * N, "b": nx * N, "Q": nx * nx * N, "R": nu * nu * N, "grad": nw,
             "D": ng * nu * N, "ug": ng * N, "lbu": N, "lbx": nb * N, "ubx": nb * N}
    v = {k: ca.MX.sym(k, sizes[k]) for k in LQ_INPUTS}
    blk = lambda name, size, k: v[name][k * size:(k + 1) * size]  # noqa: E731 (stage k's block)
    A = lambda k: blk("A", nx * nx, k - 1)  # noqa: E731 (A_k, k = 1..N-1)
    B, b, R = (lambda k, n=n, s=s: blk(n, s, k) for n, s in (("B", nx * nu), ("b", nx), ("R", nu * nu)))
    Q = lambda k: blk("Q", nx * nx, k - 1)  # noqa: E731 (Q_k, k = 1..N)
    q = lambda k: v["grad"][k * ns:k * ns + nx] if k < N else v["grad"][N * ns:]  # noqa: E731
    r = lambda k: v["grad"][k * ns + nx:(k + 1) * ns]  # noqa: E731
    A_pattern = ca.DM.ones(stage.sparsity_out(1))[:nx, :nx].sparsity()  # d Phi / d x's structural nonzeros
    back, back0, fwd = _lq_stage_backward(False, A_pattern), _lq_stage_backward(True, A_pattern), _lq_stage_forward(A_pattern)
    P, p = [None] * (N + 1), [None] * (N + 1)
    K, kff = [None] * N, [None] * N
    P[N], p[N] = Q(N), q(N)
    for k in range(N - 1, 0, -1):
        P[k], p[k], K[k], kff[k] = back(P[k + 1], p[k + 1], A(k), B(k), b(k), Q(k), R(k), q(k), r(k))
    kff[0] = back0(P[1], p[1], B(0), b(0), R(0), r(0))
    u, xs, pis = [kff[0]], [], []
    x = ca.mtimes(ca.reshape(B(0), nx, nu), kff[0]) + b(0)
    pis.append(ca.mtimes(ca.reshape(P[1], nx, nx), x) + p[1])
    xs.append(x)
    for k in range(1, N):
        uk, x, pik = fwd(x, K[k], kff[k], A(k), B(k), b(k), P[k + 1], p[k + 1])
        u.append(uk), xs.append(x), pis.append(pik)
    dw = ca.vertcat(ca.MX.zeros(nx), u[0], *[ca.vertcat(xs[k - 1], u[k]) for k in range(1, N)], xs[N - 1])  # dx_0 = 0
    U, Y = ca.horzcat(*u), ca.horzcat(*xs)[:nb, :]
    Dg = ca.vertcat(*[ca.mtimes(ca.reshape(blk("D", ng * nu, k), ng, nu), u[k]) for k in range(N)])
    t = ca.vertcat(ca.vec(U[F_Z, :]) - v["lbu"], v["ug"] - Dg, ca.vec(Y) - v["lbx"], v["ubx"] - ca.vec(Y))
    return ca.Function(name, [v[k] for k in LQ_INPUTS], [dw, ca.vertcat(*pis), t, ca.mmin(t)], list(LQ_INPUTS),
                       ["dw", "pi", "t", "margin"])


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
        # the state box of the first node (the set point's -box..box; a corridor moves it, set_reference)
        self.box_lo, self.box_hi = -self.box, self.box.copy()
        self.total_mass, self.gravity = params.total_mass, params.gravity
        self.max_swing = math.radians(s.max_swing_deg)
        self.F_max = s.max_thrust_fraction * 4 * params.thrust_max
        self.F_z_min = float(inner.min_vertical_force)
        self.max_tilt = math.radians(inner.max_tilt_deg)
        # the state constraints' bounds (BOXED order) and how they are imposed
        self.bound = np.r_[self.box, self.max_swing, self.max_swing]
        # per node 1..N (rows) the same bounds as an interval [node_lo, node_hi]: symmetric for a
        # set point, the corridor at t + tau_k for a moving reference (set_reference)
        self.node_lo, self.node_hi = np.tile(-self.bound, (N, 1)), np.tile(self.bound, (N, 1))
        self.soft = s.constraints == "soft"
        self.soft_weight = float(s.soft_weight)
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

        # Functions: the constraint rows and Jacobian (sparse, whole w) and the same data as HPIPM's
        # stage blocks (compiled together), RK4 step (rollouts)
        self.stage = stage_function(design, s.rk4_steps)
        name = f"nmpc_qp_data_N{N}_rk{s.rk4_steps}"
        self.qp_data_mx = qp_data_function(self.stage, N, name)
        self.ocp_data_mx = ocp_data_function(self.stage, N, f"nmpc_ocp_data_N{N}_rk{s.rk4_steps}")
        self.qp_check_mx = qp_check_function(N, f"nmpc_qp_check_N{N}")
        self.lq_mx = lq_function(self.stage, N, f"nmpc_lq_N{N}")
        if s.compile:
            (self.qp_data, self.ocp_data, self.qp_check, self.lq), self.compile_info = compile_cached(
                [self.qp_data_mx, self.ocp_data_mx, self.qp_check_mx, self.lq_mx], name, compiler=compiler, directory=cache)
        else:
            t0 = time.perf_counter()
            self.qp_data, self.ocp_data = self.qp_data_mx.expand(), self.ocp_data_mx.expand()
            self.qp_check, self.lq = self.qp_check_mx.expand(), self.lq_mx.expand()
            self.compile_info = Artifact(None, "", name, 0.0, time.perf_counter() - t0, False, "nmpc.compile = false")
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

        self._H_diag = Hd.diagonal().copy()
        self._H_terminal = Hd[np.ix_(self.ix[N], self.ix[N])].copy()
        self.H_dense = Hd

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
        # the last node's slice of w (the gradient's terminal block)
        self._xN = slice(int(self.ix[N][0]), int(self.ix[N][-1]) + 1)
        assert np.array_equal(self.ix[N], np.arange(self.nw)[self._xN])  # the last node is w's tail
        self._dN = np.zeros(nx)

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

    def set_reference(self, rows: np.ndarray) -> None:
        """Follow a moving reference over the horizon: ``rows`` (N + 1, :data:`REFERENCE`) the
        reference at the nodes' times t + tau_k. The cost's w_ref becomes x*_k = (R_d, alpha_d,
        beta_d, v_d, 0, 0) (the swing along g e3 + a_d, :func:`swing_of_acceleration`) and
        F*_k = (M + m)(g e3 + a_d); the box part of nodes 1..N's bounds (``node_lo``, ``node_hi``
        and the hard ``lbx``, ``ubx``) becomes the corridor at t + tau_k, shrunk by box_margin_m.
        The LQR fallback and the warm-start rollout use node 0's x*, F*. A solver reads the new
        bounds after its ``sync_bounds()``."""
        N, m = self.N, self.settings.box_margin_m
        a = rows[:, REFERENCE.a_d]
        alpha_d, beta_d = swing_of_acceleration(a, self.gravity)
        X = np.zeros((N + 1, DESIGN.size))
        X[:, DESIGN.R_b], X[:, DESIGN.R_b_dot] = rows[:, REFERENCE.R_d], rows[:, REFERENCE.v_d]
        X[:, DESIGN.alpha], X[:, DESIGN.beta] = alpha_d, beta_d
        F = self.total_mass * (a + np.array([0.0, 0.0, self.gravity]))
        self.w_ref[self.ix] = X
        self.w_ref[self.iu] = F[:N]
        self.x_ref, self.F_ref = X[0], F[0]
        box = slice(0, 3)
        self.node_lo[:, box] = rows[1:, REFERENCE.box_lo] + m
        self.node_hi[:, box] = rows[1:, REFERENCE.box_hi] - m
        rb = self.ix[1:, DESIGN.R_b]
        self.lbx[rb], self.ubx[rb] = self.node_lo[:, box], self.node_hi[:, box]
        self.box_lo, self.box_hi = self.node_lo[0, box].copy(), self.node_hi[0, box].copy()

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

    def gradient(self, w: np.ndarray, out: np.ndarray) -> np.ndarray:
        """H (w - w_ref) into ``out`` without a sparse product: H is diagonal but for the terminal
        node's block (2 (P + c_N Q))."""
        np.subtract(w, self.w_ref, out=out)
        dN = self._dN
        dN[:] = out[self._xN]
        np.multiply(out, self._H_diag, out=out)
        np.matmul(self._H_terminal, dN, out=out[self._xN])
        return out

    def cost(self, w: np.ndarray) -> float:
        d = w - self.w_ref
        return 0.5 * float(d @ (self.H @ d))

    def state_violation(self, x: np.ndarray, tol: float = 1e-9) -> str | None:
        """Which hard constraint the state x violates (None if none)."""
        R_b = x[DESIGN.R_b]
        for i, axis in enumerate("xyz"):
            if R_b[i] > self.box_hi[i] + tol or R_b[i] < self.box_lo[i] - tol:
                if self.box_lo[i] == -self.box_hi[i]:
                    return f"|{axis}| = {abs(R_b[i]):.4f} m > k_c,{axis} - nmpc.box_margin_m = {self.box_hi[i]:g} m"
                return (f"{axis} = {R_b[i]:.4f} m outside the corridor shrunk by nmpc.box_margin_m, "
                        f"[{self.box_lo[i]:g}, {self.box_hi[i]:g}] m")
        for f, name in ((DESIGN.alpha, "alpha"), (DESIGN.beta, "beta")):
            if abs(x[f]) > self.max_swing + tol:
                return f"|{name}| = {math.degrees(abs(x[f])):.2f} deg > nmpc.max_swing_deg = {self.settings.max_swing_deg:g} deg"
        return None

    def plan_violation(self, w: np.ndarray) -> np.ndarray:
        """(N, 5): how far each node 1..N of the plan ``w`` lies outside its state constraint,
        max(0, node_lo - y, y - node_hi) (for a set point max(0, |y| - bound)) for y = (R_b [m], alpha, beta [rad]) in :data:`BOXED` order;
        computed from the plan itself (not from a solver's slacks)."""
        Y = w[self.ix[1:, :BOXED.size]]
        return np.maximum(np.maximum(self.node_lo - Y, Y - self.node_hi), 0.0)

    def split(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(X (N+1, 10), F (N, 3)) of a decision vector."""
        return w[self.ix], w[self.iu]
