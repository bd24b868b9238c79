"""The CBF safety filter: ``<law>+cbf`` wraps any CasADi position law (``proposed+cbf``,
``lqr+cbf``, ``pid+cbf``, ...). Over 400 lines: the filter, its QP solver (written in CasADi
symbols so that it compiles into the closed loop's C) and the wrapped law's contract belong
together, and the brief keeps the filter in this one module.

**The problem** (Ames et al., TAC 2017, the CBF-QP; high-order CBFs after Nguyen & Sreenath,
ACC 2016, and Xiao & Belta, CDC 2019). Each position-loop step, with x the design state seen
through the observation (:func:`toolkit.model.kinematics.design_from_obs`), the measured cable
length L and the nominal masses, the rows below are checked at F_del, the force the inner loop
would deliver from the nominal command F_nom [N, world] (its tilt limit, minimum F_z and thrust
clip: :func:`delivered_force`). If every row holds, F = F_nom (untouched: the bare law's command).
Otherwise

    F = argmin_{F, s}  1/2 |F - F_del|^2 + rho sum_k s_k
        s.t.  -lo_k - s_k <= u_k^T F <= hi_k + s_k,   s_k >= 0     k = x, y, z, alpha, beta
              A_u F <= b_u                                          (the inner loop's limits: hard)

(nearest what the nominal would have got, not the raw F_nom: projecting a too-tilted F_nom onto
the cone in the Euclidean metric would raise F_z and climb; the inner loop keeps F_z instead).

**Rows.** Every constrained coordinate y (R_b,x, R_b,y, R_b,z, alpha, beta) has relative degree
two and is affine in F on the design model (:mod:`toolkit.model.affine`): y'' = a_y + b_y^T F.
Its limits |y| <= Y (Y = k_c,i - delta_i for the box, alpha_max for the swing) are the faces
h+ = Y - y >= 0 and h- = Y + y >= 0 (the signs of /work/shared/design/safety-filter.md). With
psi_1 = h' + gamma_1 h and the condition psi_1' + gamma_2 psi_1 >= 0, i.e.
h'' + (gamma_1 + gamma_2) h' + gamma_1 gamma_2 h >= 0, the two faces are one slab in F:

    b_y^T F <= -a_y - (g1 + g2) y' + g1 g2 (Y - y)      -b_y^T F <= a_y + (g1 + g2) y' + g1 g2 (Y + y)

divided by |b_y| (u_k = b_y / |b_y|: every row and slack in newtons) and tightened by the robust
term epsilon_k [N] (below). The set {h >= 0, psi_1 >= 0} of each face is forward invariant on the
design model when the rows hold; a state that starts with psi_1 < 0 is outside it (not the
filter's failure: :func:`cbf_margins` says which). The swing uses the two linear faces
alpha_max -/+ alpha instead of the note's sin^2 alpha_max - sin^2 alpha: that h has
dh/dF = -sin(2 alpha) b_alpha, zero at alpha = 0, so its row degenerates to a state condition F
cannot fix (relative degree not uniform); the linear faces keep b_alpha != 0 on Assumption 1's
domain and bound the same set. Opposite faces are parallel and never both violated (the slab
is nonempty: width 2 g1 g2 Y / |b_y| - 2 epsilon, checked at the set point), so one slack per
slab is the per-row L1 relaxation.

**Relaxation.** The slacks carry an exact L1 penalty rho = rho_0 (f_total + |F_del|): above
every multiplier of the unrelaxed problem (|lambda| <= |F - F_del| / sigma_min of the active
normals), so s = 0 whenever the rows and the input limits agree; when they conflict, F is the
input-feasible force of least total row violation, nearest F_del among those. Infeasibility never
raises; the signal ``cbf_slack`` [N] says by how much a row was given up.

**Input limits** (hard, what :func:`toolkit.plant.inner_loop.limit_tilt` and the mixer deliver):
F_z >= F_z,min, the tilt cone sqrt(F_x^2 + F_y^2) <= tan(theta_max) F_z and |F| <= f_total, as an
**inscribed polytope** (:func:`input_polytope`): a regular octagon inside the cone (vertices on
the x and y axes: full tilt along the box's axes, 92.4 % of it between them) and five planes
inside the ball (85.4 % of f_total straight up). A QP rather than an SOCP because the solver
must be straight-line CasADi arithmetic (compiled into the loop's C, evaluated symbolically by
the design-model verification's CVODES): a primal-dual interior point on linear rows converges
in a fixed number of Newton steps without a line search, an SOCP's cones would need one.

**Solver.** :func:`relaxed_qp`: Mehrotra predictor-corrector, infeasible start, the Newton system
reduced to 3 x 3 (the slacks eliminated, Cholesky written out), :data:`QP_ITERATIONS` fixed
steps; a converged iterate is frozen (no step once the residuals are below tolerance: further
steps would only meet round-off). :func:`cbf_qp`, what the filter calls, skips those frozen steps
(a Switch per step: the same iterates to the bit; about 10 of the 20 steps run on campaign
samples, and one step's code serves all, where the unrolled 20 filled the instruction cache). Over 600 random instances against Clarabel: converged
(relative residual <= 1e-8) within 16 steps, the same optimum (|F - F_ref| <= 2e-6 N; that much
only where rho ~ 4e4 leaves the optimum defined to no better in double precision);
tests/test_cbf.py re-checks 300 of them with 16 and with 20 steps. No QP is solved on a step where F_nom passes (a CasADi Switch: the compiled
loop skips the solver there; symbolic evaluation, e.g. CVODES, sees both branches).

**Robustness margin** for what the design model leaves out (inner-loop and rotor lag, the
elastic cable, parameter mismatch): two knobs of the ``[cbf]`` table, see its reasons in
examples/scenarios/base.toml. ``box_margin_m`` delta tightens the box; ``force_error_N``
epsilon_k subtracts epsilon_k from slab k's normalised rows, i.e. they hold for every force error
with |u_k^T dF| <= epsilon_k [N] between the commanded F and what reaches the design model's
dynamics.
Input-to-state safety (Kolathaya & Ames 2018) relates the two: an unmodelled acceleration
|d| <= D on y'' breaks the rows by D and keeps h >= -D / (g1 g2), so delta >= D / (g1 g2) keeps
the true box; epsilon removes the steady part of it exactly. Their values are chosen by the
analysis in :mod:`toolkit.bench.cbf` (the model-error measurement) and judged by the
multibody verification.

**What still holds of the nominal law** (the wrapped spec): its parameters (extended with
:data:`CBF_P`), its internal state (extended with the four signals), its domain margin and
faults (on its own part of p), its equilibrium (the filter is inactive in a neighbourhood of
the set point: checked when the parameters are built, so the linearisation is the nominal's).
``lyapunov`` stays declared as the nominal's candidate V, but as a *measure*, not a proof:
where the filter is inactive F = F_nom and the nominal's V_dot holds pointwise; where it acts
nothing says V_dot <= 0 (CBF-QP filters can even create equilibria on the safe set's boundary,
Reis et al. 2021), so a positive V_dot the verification reports there is the filter at work,
not a refuted proof. Not tunable by ``quadload design`` yet, and no gradient tuning (the
solver's switch makes the rollout cost non-smooth where the filter engages).

**Along a reference** (issue 15): a nominal law that tracks through its reference slot
(:attr:`toolkit.laws.contract.LawSpec.reference`, which the wrapped spec keeps: p_inner is the
head of p) is fed R_d(t) there by both loops, and the filter's box is the corridor box in the
same slot, as a centre c = (lo + hi) / 2 and half-width (hi - lo) / 2 (:func:`corridor_parameters`):
the rows are the slabs above in y = R_b,i - c_i, the faces hi - delta - R_b and R_b - lo - delta.
Between switches c is constant, so y'' is R_b'' and the rows are unchanged; at a switch the box
jumps like the barrier's. For a set point the box is [-k_c, k_c]: c = 0 and k_c exactly, the
filter of before to the bit (tests/test_reference.py's golden runs). A corridor whose box,
tightened by ``box_margin_m``, excludes the reference is refused when the law is built.

**Signals** (internal states that hold the last step's value: z_dot = (value - z) / dt_c, so
the forward-Euler update stores it; on the design model's continuous-time rollout they are
those values through a first-order lag of dt_c): ``cbf_active`` (1 when a row failed at F_del
and the QP ran), ``cbf_slack`` (the largest relaxation [N]; a step counts as relaxed above
:data:`RELAXED_TOL_N`), ``cbf_correction`` |F - F_del| [N] (what the filter changed beyond the
inner loop's own limiting), ``cbf_residual`` (the QP's final relative KKT residual).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from functools import lru_cache

import casadi as ca
import numpy as np

from toolkit.codegen import symbol_name
from toolkit.errors import QuadloadError
from toolkit.laws.contract import Equilibrium, LawParameters, LawSpec, Lyapunov, WrapperSpec
from toolkit.model.affine import affine_terms
from toolkit.model.kinematics import design_from_obs
from toolkit.model.layouts import OBS, Layout
from toolkit.model.reference import REFERENCE
from toolkit.plant.inner_loop import limit_tilt
from toolkit.validate import Number, Vector, check_table

QP_ITERATIONS = 20  # Newton steps of relaxed_qp: 16 were the most any tested instance needed
CONE_SIDES = 8  # sides of the octagon inscribed in the tilt cone
N_SLABS = 5  # x, y, z, alpha, beta
SLABS = ("x", "y", "z", "alpha", "beta")
N_INPUT = CONE_SIDES + 1 + 5  # cone, F_z >= F_min, the ball's five planes
RELAXED_TOL_N = 1e-6  # cbf_slack above this counts as a relaxed step [N]
SIGNALS = ("cbf_active", "cbf_slack", "cbf_correction", "cbf_residual")
# the solver stops (freezes its iterate) when every relative residual is below this: primal rows,
# stationarity in F and in s, and complementarity, each relative to the size of its terms
TOL = 1e-10

CBF_P = Layout("cbf_params", [
    ("k_c", 3), ("margin", 3), ("gamma", 2), ("swing_max", 1), ("force_error", N_SLABS), ("M", 1), ("m", 1), ("g", 1),
    ("rho0", 1), ("f_total", 1), ("dt_c", 1), ("F_ref", 3), ("A_u", 3 * N_INPUT), ("b_u", N_INPUT),
    ("max_tilt", 1), ("min_vertical_force", 1), ("thrust_cap", 1), ("box_centre", 3)])

SCHEMA = {
    "gamma": Vector(2, low=0.0, low_open=True, unit="1/s"),
    "box_margin_m": Vector(3, low=0.0, low_open=True, unit="m"),
    "max_swing_deg": Number(0.0, 90.0, low_open=True, high_open=True, unit="deg"),
    "force_error_N": Vector(N_SLABS, low=0.0, unit="N"),
    "thrust_fraction": Number(0.0, 1.0, low_open=True),
    "min_vertical_fraction": Number(0.0, 1.0, high_open=True),
    "relaxation_weight": Number(low=0.0, low_open=True),
}


# --- rows ------------------------------------------------------------------------------------

def hocbf_slab(y, y_dot, a_y, b_y, Y, g1, g2, eps):
    """The two faces Y -/+ y >= 0 of a relative-degree-two coordinate (y'' = a_y + b_y^T F) as one
    normalised slab ``-lo <= u^T F <= hi`` [N] (the module docstring), tightened by ``eps`` [N]."""
    nb = ca.norm_2(b_y)
    hi = (-a_y - (g1 + g2) * y_dot + g1 * g2 * (Y - y)) / nb - eps
    lo = (a_y + (g1 + g2) * y_dot + g1 * g2 * (Y + y)) / nb - eps
    return b_y / nb, hi, lo


def _design_params(obs, q):
    return ca.vertcat(q[CBF_P.M], q[CBF_P.m], obs[OBS.L], q[CBF_P.g])


def _coordinates(obs, q):
    """Per slab: (y, y_dot, limit Y) on the tightened set; the box's coordinates are centred on
    ``box_centre`` (zero for a set point's box |R_b,i| <= k_c,i: y is R_b,i to the bit)."""
    box = q[CBF_P.k_c] - q[CBF_P.margin]
    out = [(obs[OBS.R_b][i] - q[CBF_P.box_centre][i], obs[OBS.R_b_dot][i], box[i]) for i in range(3)]
    out += [(obs[OBS.alpha], obs[OBS.alpha_dot], q[CBF_P.swing_max]), (obs[OBS.beta], obs[OBS.beta_dot], q[CBF_P.swing_max])]
    return out


@lru_cache(maxsize=1)
def cbf_rows() -> ca.Function:
    """``cbf_rows(obs, q) -> (U, hi, lo)``: the five slabs (rows of U unit normals, hi and lo [N])
    at the observation ``obs`` with filter parameters ``q`` (:data:`CBF_P`)."""
    obs, q = ca.SX.sym("obs", OBS.size), ca.SX.sym("q", CBF_P.size)
    t = affine_terms(design_from_obs(obs), _design_params(obs, q))
    drift = [t.a[0], t.a[1], t.a[2], t.a_alpha, t.a_beta]
    gain = [t.B[0, :].T, t.B[1, :].T, t.B[2, :].T, t.b_alpha, t.b_beta]
    g1, g2, eps = q[CBF_P.gamma][0], q[CBF_P.gamma][1], q[CBF_P.force_error]
    slabs = [hocbf_slab(y, yd, a, b, Y, g1, g2, eps[k]) for k, ((y, yd, Y), a, b) in enumerate(zip(_coordinates(obs, q), drift, gain))]
    U = ca.horzcat(*[u for u, _, _ in slabs]).T
    hi = ca.vertcat(*[h for _, h, _ in slabs])
    lo = ca.vertcat(*[lo for _, _, lo in slabs])
    return ca.Function("cbf_rows", [obs, q], [U, hi, lo], ["obs", "q"], ["U", "hi", "lo"])


@lru_cache(maxsize=1)
def cbf_margins() -> ca.Function:
    """``cbf_margins(obs, q) -> (h, psi1)`` over the ten faces (x+, x-, y+, ..., beta-) of the
    tightened set: the state is in the filter's invariant set iff every h >= 0 and psi1 >= 0."""
    obs, q = ca.SX.sym("obs", OBS.size), ca.SX.sym("q", CBF_P.size)
    g1 = q[CBF_P.gamma][0]
    h, psi = [], []
    for y, yd, Y in _coordinates(obs, q):
        for sign in (1, -1):
            h.append(Y - sign * y)
            psi.append(-sign * yd + g1 * (Y - sign * y))
    return ca.Function("cbf_margins", [obs, q], [ca.vertcat(*h), ca.vertcat(*psi)], ["obs", "q"], ["h", "psi1"])


FACES = tuple(f"{k}{s}" for k in SLABS for s in "+-")


# --- the input set -----------------------------------------------------------------------------

def polytope_vertices(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Every vertex of {F : A F <= b} (3-D; by enumerating row triples)."""
    out = []
    for rows in itertools.combinations(range(A.shape[0]), 3):
        M = A[list(rows)]
        if abs(np.linalg.det(M)) < 1e-10:
            continue
        v = np.linalg.solve(M, b[list(rows)])
        if np.all(A @ v <= b + 1e-9 * (1 + np.abs(b))):
            out.append(v)
    return np.array(out)


def input_polytope(max_tilt: float, f_min: float, f_total: float) -> tuple[np.ndarray, np.ndarray]:
    """(A_u, b_u): unit-normal rows of a polytope inside {F_z >= f_min, tilt <= max_tilt [rad],
    |F| <= f_total [N]}: the octagon inscribed in the cone, F_z >= f_min, and the planes with
    normals e3 and (sin t cos k pi/2, sin t sin k pi/2, cos t), t = max_tilt, at the offset that
    puts every vertex of the polytope (with f_min = 0, which contains the one with f_min) in the ball."""
    t = math.tan(max_tilt)
    rows, offsets = [], []
    for k in range(CONE_SIDES):
        phi = math.pi / CONE_SIDES + 2 * math.pi * k / CONE_SIDES  # normals between the axes
        n = np.array([math.cos(phi), math.sin(phi), -t * math.cos(math.pi / CONE_SIDES)])
        rows.append(n / np.linalg.norm(n))
        offsets.append(0.0)
    rows.append(np.array([0.0, 0.0, -1.0]))
    offsets.append(0.0)
    cap = [np.array([0.0, 0.0, 1.0])] + [np.array([math.sin(max_tilt) * math.cos(k * math.pi / 2),
                                                    math.sin(max_tilt) * math.sin(k * math.pi / 2), math.cos(max_tilt)])
                                         for k in range(4)]
    A = np.array(rows + cap)
    unit = np.array(offsets + [1.0] * len(cap))
    reach = np.linalg.norm(polytope_vertices(A, unit), axis=1).max()
    b = np.array(offsets + [f_total / reach] * len(cap))
    b[CONE_SIDES] = -f_min
    return A, b


# --- the QP solver -------------------------------------------------------------------------------

def _cholesky3(K):
    """A solver for the 3 x 3 SPD system K (Cholesky, written out)."""
    l00 = ca.sqrt(K[0, 0])
    l10, l20 = K[1, 0] / l00, K[2, 0] / l00
    l11 = ca.sqrt(K[1, 1] - l10**2)
    l21 = (K[2, 1] - l20 * l10) / l11
    l22 = ca.sqrt(K[2, 2] - l20**2 - l21**2)

    def solve(r):
        y0 = r[0] / l00
        y1 = (r[1] - l10 * y0) / l11
        y2 = (r[2] - l20 * y0 - l21 * y1) / l22
        x2 = y2 / l22
        x1 = (y1 - l21 * x2) / l11
        return ca.vertcat((y0 - l10 * x1 - l20 * x2) / l00, x1, x2)

    return solve


def _gram(U, d):
    """sum_j d_j u_j u_j^T over the rows u_j of U (3 x 3)."""
    e = {(i, k): ca.dot(d, U[:, i] * U[:, k]) for i in range(3) for k in range(i, 3)}
    return ca.vertcat(*[ca.horzcat(*[e[min(i, k), max(i, k)] for k in range(3)]) for i in range(3)])


def _to_boundary(v, dv):
    """The largest step a <= inf with v + a dv >= 0 (v > 0)."""
    return ca.mmin(ca.if_else(dv < 0, -v / dv, ca.inf))


def _residuals(F, s, w, lam, data):
    """The residuals of an iterate (F, s, w, lam) of :func:`relaxed_qp`'s problem ``data`` =
    (F_nom, U, hi, lo, A, b, rho): (r, rF, rs, mu, res), see there."""
    F_nom, U, hi, lo, A, b, rho = data
    n = 3 * U.shape[0] + A.shape[0]
    scale = 1 + ca.norm_inf(F_nom)  # [N]
    UF = U @ F
    r = [UF - s + w[0] - hi, -UF - s + w[1] - lo, -s + w[2], A @ F + w[3] - b]
    pull_rows, pull_input = U.T @ (lam[0] - lam[1]), A.T @ lam[3]
    rF = F - F_nom + pull_rows + pull_input
    rs = rho - lam[0] - lam[1] - lam[2]
    mu = sum(ca.dot(wk, lk) for wk, lk in zip(w, lam)) / n
    # each residual relative to the size of its terms, so one tolerance fits every scale of
    # F_nom and of rho; complementarity per row as min(w, l): the newtons a row could still
    # give (w) or still pull with (l)
    res = ca.vertcat(ca.mmax(ca.fabs(ca.vertcat(*r))) / scale,
                     ca.norm_inf(rF) / (scale + ca.norm_inf(pull_rows) + ca.norm_inf(pull_input)),
                     ca.norm_inf(rs) / rho,
                     ca.mmax(ca.fmin(ca.vertcat(*w), ca.vertcat(*lam))) / scale)
    return r, rF, rs, mu, res


def _start(F0, data):
    """The infeasible start (F0, s, w, lam) of :func:`relaxed_qp`: every row with slack >= 1."""
    _, U, hi, lo, A, b, rho = data
    nk, nu = U.shape[0], A.shape[0]
    F = F0
    UF = U @ F
    s = ca.fmax(ca.fmax(UF - hi, -UF - lo), 0) + 1
    w = [hi - UF + s, lo + UF + s, s, ca.fmax(b - A @ F, 1)]
    lam = [ca.SX.ones(nk) * rho / 3, ca.SX.ones(nk) * rho / 3, ca.SX.ones(nk) * rho / 3, ca.SX.ones(nu)]
    return F, s, w, lam


def _step(F, s, w, lam, residuals, data, done, tau):
    """One Mehrotra predictor-corrector step from (F, s, w, lam), whose ``residuals`` are
    :func:`_residuals`'; no step (a = 0) when ``done`` or when round-off spoilt the step."""
    F_nom, U, hi, lo, A, b, rho = data
    n = 3 * U.shape[0] + A.shape[0]
    Ut, At = U.T, A.T
    r, rF, rs, mu, _ = residuals
    d = [lk / wk for wk, lk in zip(w, lam)]
    dsum, ddif = d[0] + d[1] + d[2], d[0] - d[1]
    # a slab's weight after eliminating its slack, d1 + d2 - (d1 - d2)^2 / dsum, written without
    # the cancellation (a relaxed row has d1 -> inf and weighs 4 d2 + d3 -> 0: it no longer binds F)
    slab = (4 * d[0] * d[1] + d[2] * (d[0] + d[1])) / dsum
    solve = _cholesky3(ca.SX.eye(3) + _gram(U, slab) + _gram(A, d[3]))

    def newton(c):
        # the Newton step for complementarity targets w_j l_j -> w_j l_j - c_j (slacks eliminated)
        e = [dk * rk - ck / wk for dk, rk, ck, wk in zip(d, r, c, w)]
        rhsF = -rF - Ut @ (e[0] - e[1]) - At @ e[3]
        rhss = -rs + e[0] + e[1] + e[2]
        dF = solve(rhsF + Ut @ (ddif * rhss / dsum))
        UdF = U @ dF
        ds = (rhss + ddif * UdF) / dsum
        Adv = [UdF - ds, -UdF - ds, -ds, A @ dF]
        dl = [dk * (ak + rk) - ck / wk for dk, ak, rk, ck, wk in zip(d, Adv, r, c, w)]
        dw = [-(ck + wk * dlk) / lk for ck, wk, dlk, lk in zip(c, w, dl, lam)]
        return dF, ds, dw, dl

    W, L = ca.vertcat(*w), ca.vertcat(*lam)
    _, _, dw, dl = newton([wk * lk for wk, lk in zip(w, lam)])  # predictor (affine scaling)
    DW, DL = ca.vertcat(*dw), ca.vertcat(*dl)
    a_aff = ca.fmin(1, ca.fmin(_to_boundary(W, DW), _to_boundary(L, DL)))
    sigma = (ca.dot(W + a_aff * DW, L + a_aff * DL) / n / mu) ** 3
    dF, ds, dw, dl = newton([wk * lk + dwk * dlk - sigma * mu for wk, lk, dwk, dlk in zip(w, lam, dw, dl)])
    a = ca.fmin(1, tau * ca.fmin(_to_boundary(W, ca.vertcat(*dw)), _to_boundary(L, ca.vertcat(*dl))))
    finite = ca.fabs(ca.sum1(ca.vertcat(dF, ds, *dw, *dl))) < ca.inf  # false for NaN and inf
    a = ca.if_else(ca.logic_or(done, ca.logic_not(ca.logic_and(finite, a >= 0))), 0, a)  # converged, or a
    # step round-off has spoilt: stay (the residual output says where it stopped)
    F, s = F + a * dF, s + a * ds
    w = [wk + a * dk for wk, dk in zip(w, dw)]
    lam = [lk + a * dk for lk, dk in zip(lam, dl)]
    return F, s, w, lam


def relaxed_qp(F_nom, U, hi, lo, A, b, rho, F0, iterations: int = QP_ITERATIONS, tau: float = 0.995):
    """The filter's QP (module docstring) by a primal-dual interior point (Mehrotra), in CasADi
    SX. Rows: U F - s + w1 = hi, -U F - s + w2 = lo, -s + w3 = 0, A F + w4 = b, every w >= 0
    with multipliers l >= 0. Returns (F, s, residual): residual = the largest of the primal
    residual and the complementarity max_j min(w_j, l_j) [N] over 1 + |F_nom|_inf, the
    stationarity in F over the size of its terms and the stationarity in s over rho.
    ``iterations`` steps, each computed whether or not an earlier one converged (straight-line
    arithmetic; :func:`cbf_qp` is the same iterates without the steps after convergence)."""
    data = (F_nom, U, hi, lo, A, b, rho)
    F, s, w, lam = _start(F0, data)
    for _ in range(iterations):
        residuals = _residuals(F, s, w, lam, data)
        done = ca.mmax(residuals[4]) <= TOL
        F, s, w, lam = _step(F, s, w, lam, residuals, data, done, tau)
    return F, s, ca.mmax(_residuals(F, s, w, lam, data)[4])


def _qp_args():
    return [ca.SX.sym("F_nom", 3), ca.SX.sym("U", N_SLABS, 3), ca.SX.sym("hi", N_SLABS), ca.SX.sym("lo", N_SLABS),
            ca.SX.sym("A", N_INPUT, 3), ca.SX.sym("b", N_INPUT), ca.SX.sym("rho"), ca.SX.sym("F0", 3)]


QP_IN = ["F_nom", "U", "hi", "lo", "A", "b", "rho", "F0"]
QP_OUT = ["F", "s", "residual"]


def _mx_qp_args():
    return [ca.MX.sym(name, *a.shape) for name, a in zip(QP_IN, _qp_args())]


def _qp_iterate_layout() -> Layout:
    """The iterate and its residuals as one vector: what :func:`cbf_qp`'s steps pass on."""
    nk, nu = N_SLABS, N_INPUT
    sizes = [("F", 3), ("s", nk)] + [(f"w{k}", nk) for k in range(3)] + [("w3", nu)]
    sizes += [(f"l{k}", nk) for k in range(3)] + [("l3", nu)]
    sizes += [(f"r{k}", nk) for k in range(3)] + [("r3", nu), ("rF", 3), ("rs", nk), ("mu", 1), ("res", 4)]
    return Layout("qp_iterate", sizes)


@lru_cache(maxsize=1)
def cbf_qp() -> ca.Function:
    """``cbf_qp(F_nom, U, hi, lo, A, b, rho, F0) -> (F, s, residual)``: :func:`relaxed_qp`, with
    the steps after convergence skipped (an MX Function: QP_ITERATIONS Switches between one step
    and keeping the iterate, on "converged").

    The iterates are :func:`relaxed_qp`'s: a converged iterate gets a = 0 there, i.e. it stays
    (F + 0 dF is F for every finite dF; its residuals, recomputed from the same numbers, stay
    below TOL), so skipping those steps gives the same F, s and residual, bit for bit
    (tests/test_cbf.py checks it); a compiled loop then pays about half the steps (campaign
    samples converge in 8 to 18, mean 10: see docs/compiled.md)."""
    X = _qp_iterate_layout()
    sx, x = _qp_args(), ca.SX.sym("x", X.size)
    data = tuple(sx[:7])

    def pack(F, s, w, lam, residuals):
        r, rF, rs, mu, res = residuals
        return ca.vertcat(F, s, *w, *lam, *r, rF, rs, mu, res)

    def unpack(v):
        w = [v[X[f"w{k}"]] for k in range(4)]
        lam = [v[X[f"l{k}"]] for k in range(4)]
        residuals = ([v[X[f"r{k}"]] for k in range(4)], v[X.rF], v[X.rs], v[X.mu], v[X.res])
        return v[X.F], v[X.s], w, lam, residuals

    def converged(v):
        return ca.mmax(v[X.res]) <= TOL

    # the first step inside the start: relaxed_qp builds it on the start's expressions, and SX's
    # construction-time rewrites there (e.g. (w l) / w -> l with w, l known) are not all exact;
    # from the second step on, the iterate's expressions allow none, so a step on a symbolic
    # iterate computes what relaxed_qp computes (tests/test_cbf.py: bit-equal on random instances)
    F, s, w, lam = _start(sx[7], data)
    residuals = _residuals(F, s, w, lam, data)
    F, s, w, lam = _step(F, s, w, lam, residuals, data, ca.mmax(residuals[4]) <= TOL, 0.995)
    x0 = pack(F, s, w, lam, _residuals(F, s, w, lam, data))
    start = ca.Function("cbf_qp_start", sx, ca.cse([x0, converged(x0)]), QP_IN, ["x", "done"])
    F, s, w, lam, residuals = unpack(x)
    # taken only when not converged: done = 0 leaves relaxed_qp's step as it is
    F, s, w, lam = _step(F, s, w, lam, residuals, data, ca.SX(0), 0.995)
    x1 = pack(F, s, w, lam, _residuals(F, s, w, lam, data))
    step = ca.Function("cbf_qp_step", [x] + sx[:7], ca.cse([x1, converged(x1)]), ["x"] + QP_IN[:7], ["x_next", "done"])
    stay = ca.Function("cbf_qp_stay", [x] + sx[:7], [x, ca.SX(1)], ["x"] + QP_IN[:7], ["x_next", "done"])
    advance = ca.Function.if_else("cbf_qp_advance", stay, step)  # (done, x, data) -> (x, done)
    mx = _mx_qp_args()
    xk, done = start(*mx)
    for _ in range(QP_ITERATIONS - 1):
        xk, done = advance(done, xk, *mx[:7])
    return ca.Function("cbf_qp", mx, [xk[X.F], xk[X.s], ca.mmax(xk[X.res])], QP_IN, QP_OUT)


def _branches() -> tuple[ca.Function, ca.Function]:
    """(pass, solve): ``(F_nom, U, hi, lo, A, b, rho, F0) -> (F, signals)`` with signals
    (largest slack, |F - F_nom|, residual); both are evaluated where the filter runs symbolically
    (the design-model CVODES), so the norm is one whose derivative exists at 0."""
    args = _qp_args()
    passthrough = ca.Function("cbf_pass", args, [args[0], ca.SX.zeros(3)], QP_IN, ["F", "signals"])
    F_nom, F, s, res = ca.SX.sym("F_nom", 3), ca.SX.sym("F", 3), ca.SX.sym("s", N_SLABS), ca.SX.sym("residual")
    change = ca.sqrt(ca.sumsqr(F - F_nom) + 1e-300)
    signals = ca.Function("cbf_signals", [F_nom, F, s, res], [ca.vertcat(ca.mmax(s), change, res)])
    mx = _mx_qp_args()
    F, s, res = cbf_qp()(*mx)
    solve = ca.Function("cbf_solve", mx, [F, signals(mx[0], F, s, res)], QP_IN, ["F", "signals"])
    return passthrough, solve


def delivered_force(F, q):
    """What the inner loop makes of a force command F [N]: its tilt limit and minimum vertical
    force (:func:`toolkit.plant.inner_loop.limit_tilt`), then |F| <= 4 f_max (its thrust clip)."""
    F_lim, _ = limit_tilt(F, q[CBF_P.max_tilt], q[CBF_P.min_vertical_force])
    return F_lim * ca.fmin(1, q[CBF_P.thrust_cap] / ca.fmax(ca.norm_2(F_lim), 1e-300))


@lru_cache(maxsize=1)
def cbf_filter() -> ca.Function:
    """``cbf_filter(obs, F_nom, q) -> (F, signals)`` (signals: :data:`SIGNALS`). The rows are
    checked at the force the inner loop would deliver from F_nom (:func:`delivered_force`): if
    they hold, F = F_nom (no QP solved: the bare law's command, limited by the inner loop as
    always); else F is :func:`cbf_qp`'s answer nearest that delivered force, inside the input
    polytope (so the inner loop passes it unchanged)."""
    branch = ca.Function.if_else("cbf_branch", *_branches())
    obs, F_nom, q = ca.MX.sym("obs", OBS.size), ca.MX.sym("F_nom", 3), ca.MX.sym("q", CBF_P.size)
    U, hi, lo = cbf_rows()(obs, q)
    A, b = ca.reshape(q[CBF_P.A_u], N_INPUT, 3), q[CBF_P.b_u]
    F_del = delivered_force(F_nom, q)
    UF = U @ F_del
    safe = ca.mmax(ca.vertcat(UF - hi, -UF - lo)) <= 0
    rho = q[CBF_P.rho0] * (q[CBF_P.f_total] + ca.norm_2(F_del))
    F_qp, sig = branch(safe, F_del, U, hi, lo, A, b, rho, q[CBF_P.F_ref])
    F = ca.if_else(safe, F_nom, F_qp)
    signals = ca.vertcat(1 - safe, sig)
    return ca.Function("cbf_filter", [obs, F_nom, q], [F, signals], ["obs", "F_nom", "q"], ["F", "signals"])


# --- parameters --------------------------------------------------------------------------------

def _set_point_rows(q: np.ndarray, set_point, L: float) -> tuple[np.ndarray, np.ndarray]:
    """The rows' margins hi and lo [N] at hover over the set point (every one must be > 0)."""
    obs = np.zeros(OBS.size)
    obs[OBS.R_b], obs[OBS.L] = set_point, L
    U, hi, lo = cbf_rows()(obs, q)
    F = q[CBF_P.F_ref]
    UF = np.asarray(U) @ F
    return np.asarray(hi).ravel() - UF, np.asarray(lo).ravel() + UF


def cbf_parameters(scenario, params) -> np.ndarray:
    """q (:data:`CBF_P`) from the validated ``[cbf]`` table, the task's box, the inner loop's
    limits and the nominal plant; refused (one line naming the limit) when the filter could not
    leave hover at the set point alone."""
    s = check_table(scenario.tables.get("cbf", {}), "cbf", SCHEMA)
    M, m, g = params.quad_mass, params.payload_mass, params.gravity
    weight = (M + m) * g
    k_c, delta, R_d = np.asarray(scenario.task.k_c), np.asarray(s["box_margin_m"]), np.asarray(scenario.task.set_point)
    for i, axis in enumerate("xyz"):
        if not abs(R_d[i]) < k_c[i] - delta[i]:
            raise QuadloadError(f"scenario 'cbf.box_margin_m[{i}]' = {delta[i]:g} m leaves the set point outside the filter's box: "
                                f"|{axis}_d| = {abs(R_d[i]):g} m must be < task.k_c[{i}] - box_margin_m[{i}] = {k_c[i] - delta[i]:g} m")
    f_total = s["thrust_fraction"] * 4 * params.thrust_max
    f_min = max(scenario.inner.min_vertical_force, s["min_vertical_fraction"] * weight)
    A, b = input_polytope(math.radians(scenario.inner.max_tilt_deg), f_min, f_total)
    F_ref = np.array([0.0, 0.0, weight])
    if not f_min < weight:
        raise QuadloadError(f"the filter's minimum vertical force {f_min:g} N (inner_loop.min_vertical_force, "
                            f"cbf.min_vertical_fraction) must be below the hover force (M + m) g = {weight:g} N")
    if not np.all(A @ F_ref < b):
        raise QuadloadError(f"scenario 'cbf.thrust_fraction' = {s['thrust_fraction']:g}: the filter's thrust limit (inscribed in "
                            f"{s['thrust_fraction']:g} x 4 x {params.thrust_max:g} N = {f_total:g} N) cannot hold the hover force "
                            f"(M + m) g = {weight:g} N")
    q = CBF_P.pack(k_c=k_c, margin=delta, gamma=s["gamma"], swing_max=math.radians(s["max_swing_deg"]),
                   force_error=s["force_error_N"], M=M, m=m, g=g, rho0=s["relaxation_weight"], f_total=f_total,
                   dt_c=1.0 / scenario.rates.position_hz, F_ref=F_ref, A_u=A.reshape(-1, order="F"), b_u=b,
                   max_tilt=math.radians(scenario.inner.max_tilt_deg), min_vertical_force=scenario.inner.min_vertical_force,
                   thrust_cap=4 * params.thrust_max, box_centre=np.zeros(3))
    if scenario.reference.moving:
        out = scenario.reference.first_outside(delta, scenario.reference.end_s, 1e-2)
        if out is not None:
            t, i, value, lo, hi = out
            raise QuadloadError(f"scenario 'cbf.box_margin_m[{i}]' = {delta[i]:g} m: the filter's box excludes the reference at "
                                f"t = {t:.2f} s: {'xyz'[i]}_d = {value:.3f} m is not inside the corridor shrunk by it, [{lo:g}, {hi:g}] m")
    up, down = _set_point_rows(q, R_d, params.static_cable_length)
    for k, name in enumerate(SLABS):
        for side, margin in (("+", up[k]), ("-", down[k])):
            if not margin > 0:
                raise QuadloadError(
                    f"scenario 'cbf.force_error_N[{k}]' = {s['force_error_N'][k]:g} N: at hover over the set point the filter's "
                    f"{name}{side} row already fails (margin {margin:.4g} N): raise cbf.gamma, or lower force_error_N "
                    f"or box_margin_m")
    return q


# --- the wrapped law -----------------------------------------------------------------------------

_LAWS: dict[str, ca.Function] = {}


def corridor_parameters(q, r):
    """q with the filter's box taken from a :data:`toolkit.model.reference.REFERENCE` vector
    ``r``: the active corridor box [lo, hi] as centre (lo + hi) / 2 and half-width (hi - lo) / 2
    (for a set point's box [-k_c, k_c]: centre 0 and k_c, both exact). CasADi (MX)."""
    lo, hi = r[REFERENCE.box_lo], r[REFERENCE.box_hi]
    out = ca.MX(q)
    out[CBF_P.k_c] = (hi - lo) / 2
    out[CBF_P.box_centre] = (hi + lo) / 2
    return out


def filtered_law(inner: LawSpec) -> ca.Function:
    """``<inner>_cbf_law(obs, z, p) -> (F, z_dot)``: z = (z_inner, signals), p = (p_inner, q).
    A nominal law that tracks a reference through its slot of p_inner (:attr:`LawSpec.reference`)
    is fed it there as before, and the filter's box follows the corridor in the same slot
    (:func:`corridor_parameters`)."""
    if inner.name not in _LAWS:
        nominal = inner.law()
        nz, n_p = nominal.size1_in(1), nominal.size1_in(2)
        obs, z, p = ca.MX.sym("obs", OBS.size), ca.MX.sym("z", nz + len(SIGNALS)), ca.MX.sym("p", n_p + CBF_P.size)
        F_nom, z_dot = nominal(obs, z[:nz], p[:n_p])
        q = p[n_p:]
        if inner.reference is not None:
            q = corridor_parameters(q, p[:n_p][inner.reference])
        F, signals = cbf_filter()(obs, F_nom, q)
        # the signals' "states" take the value of this step: z + dt_c (value - z) / dt_c
        z_dot = ca.vertcat(z_dot, (signals - z[nz:]) / q[CBF_P.dt_c])
        name = "".join(c if c.isalnum() else "_" for c in inner.name) + "_cbf_law"
        _LAWS[inner.name] = ca.Function(name, [obs, z, p], [F, z_dot], ["obs", "z", "p"], ["F", "z_dot"])
    return _LAWS[inner.name]


def _split(inner: LawSpec, params: LawParameters) -> LawParameters:
    """The nominal law's own LawParameters inside the wrapped ones."""
    n_p, nz = params.p.size - CBF_P.size, params.z0.size - len(SIGNALS)
    return LawParameters(p=params.p[:n_p], z0=params.z0[:nz], z_lower=params.z_lower[:nz], z_upper=params.z_upper[:nz])


def wrap(inner: LawSpec) -> LawSpec:
    """The spec of ``<inner>+cbf`` (module docstring: what holds and what does not)."""
    if inner.law is None or inner.parameters is None:
        raise QuadloadError(f"'{inner.name}+cbf': the cbf filter wraps a CasADi law (law(obs, z, p)); '{inner.name}' has none")
    n_sig = len(SIGNALS)
    inf = np.full(n_sig, math.inf)

    def parameters(settings, scenario, params) -> LawParameters:
        nominal = inner.parameters(settings, scenario, params)
        q = cbf_parameters(scenario, params)
        return LawParameters(p=np.concatenate([nominal.p, q]), z0=np.concatenate([nominal.z0, np.zeros(n_sig)]),
                             z_lower=np.concatenate([nominal.z_lower, -inf]), z_upper=np.concatenate([nominal.z_upper, inf]))

    def equilibrium(params: LawParameters, p_design: np.ndarray) -> Equilibrium:
        eq = inner.equilibrium(_split(inner, params), p_design)
        # the filter is inactive near the set point (checked in parameters): its signals hold 0
        return Equilibrium(x=eq.x, z=np.concatenate([eq.z, np.zeros(n_sig)]), frozen=tuple(eq.frozen) + (True,) * n_sig)

    def n_p_inner() -> int:
        return inner.law().size1_in(2)

    def domain_margin() -> ca.Function:
        fn = inner.domain_margin()
        obs, p = ca.MX.sym("obs", OBS.size), ca.MX.sym("p", n_p_inner() + CBF_P.size)
        return ca.Function(f"{fn.name()}_cbf", [obs, p], [fn(obs, p[:n_p_inner()])], ["obs", "p"], ["margin"])

    def domain_reason(obs, margins, p):
        return inner.domain_reason(obs, margins, p[:p.size - CBF_P.size])

    def lyapunov() -> Lyapunov:
        nominal = inner.lyapunov()
        nz = len(inner.z_names)

        def V(s, p, q, lay):
            s_inner = ca.vertcat(s[lay.x], s[lay.L], s[lay.z][:nz]) if nz else ca.vertcat(s[lay.x], s[lay.L])
            return nominal.V(s_inner, p[:n_p_inner()], q)

        return Lyapunov.of(V, nz + n_sig, n_p_inner() + CBF_P.size, symbol_name(f"{inner.name}_cbf"))

    def fault(f):
        return lambda p: np.concatenate([f(p[:p.size - CBF_P.size]), p[p.size - CBF_P.size:]])

    return dataclasses.replace(
        inner,
        name=f"{inner.name}+cbf",
        description=f"{inner.name} through the CBF safety filter (HOCBF rows for the barrier box and the swing limit, "
                    "the inner loop's force limits, relaxed only when they conflict)",
        colour=_darker(inner.colour),
        gains_provenance=f"{inner.gains_provenance} Safety filter: the [cbf] table (class-K gains, margins: "
                         "examples/scenarios/base.toml).",
        law=lambda: filtered_law(inner),
        parameters=parameters,
        z_names=tuple(inner.z_names) + SIGNALS,
        logged=tuple(inner.logged_signals) + SIGNALS,
        equilibrium=equilibrium if inner.equilibrium is not None else None,
        domain_margin=domain_margin if inner.domain_margin is not None else None,
        domain_reason=domain_reason if inner.domain_reason is not None else None,
        lyapunov=lyapunov if inner.lyapunov is not None else None,
        gradient_tuning=False,
        tunable=False,
        tuning_bounds=None,
        faults={k: fault(f) for k, f in inner.faults.items()},
        build=None,
        rank=inner.rank + 1,
    )


def _darker(colour: str) -> str:
    """The wrapped law's hue: the nominal's, 40 % darker (the pair reads as one family)."""
    rgb = [int(colour[i:i + 2], 16) for i in (1, 3, 5)]
    return "#" + "".join(f"{round(0.6 * c):02x}" for c in rgb)


CBF = WrapperSpec(name="cbf", description="CBF safety filter: a QP keeps the barrier box, the swing limit and the force limits",
                  wrap=wrap, table="cbf", schema=SCHEMA)
