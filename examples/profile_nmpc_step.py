"""Where one real-time NMPC step's time goes, call by call: ``python examples/profile_nmpc_step.py [--calls N]``.

Runs Case 1 (multibody plant, 1 s closed loop) with the real-time NMPC, then times each piece of
one step on the QP the loop ended with, ``--calls`` times each (median, us, ``time.perf_counter_ns``):
the shift, the compiled QP data (CasADi: RK4 and its Jacobian on every interval), the NumPy bounds
and gradient, the LQ shortcut's compiled Riccati solve, HPIPM's ``d_ocp_qp_set_all`` and the warm
start's ``set_solution``, the interior point itself per iteration count (cold, 1..4 iterations), ``get_all``, the compiled re-check, and
one ctypes call with no work (``d_ocp_qp_ipm_get_status``). ``quadload bench nmpc`` gives the same
phases measured inside the closed loop (docs/nmpc-speed.md).
"""

from __future__ import annotations

import argparse
import ctypes
import os
import time

import numpy as np

from toolkit.laws.nmpc import make_nmpc
from toolkit.laws.nmpc.ocp_sqp import QP_WARM_START
from toolkit.simulation.run import run_scenario, system_for
from toolkit.simulation.scenario import load_scenario


def median_us(call, calls: int) -> float:
    """Median wall time of ``call()`` over ``calls`` calls [us]."""
    ts = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter_ns()
        call()
        ts[i] = time.perf_counter_ns() - t0
    return float(np.median(ts) / 1e3)


def profile(calls: int) -> dict[str, float]:
    """Each piece of a real-time step [us, median over ``calls``], after a 1 s Case 1 run."""
    sc = load_scenario("case1", ["duration_s=1"])
    ctl = make_nmpc(sc)
    run_scenario(sc, ctl, system_for(sc))
    pb, s = ctl.problem, ctl.solver
    qp, lib = s.fast, s.fast.lib
    status = ctypes.c_int()
    res = {
        "shift (SciPy CSR product)": median_us(lambda: pb.shift @ s.w, calls),
        "QP data (compiled CasADi: RK4 + Jacobian, 40 intervals)": median_us(s._lin, calls),
        "gradient (NumPy)": median_us(lambda: pb.gradient(s.w, s.grad), calls),
        "linearise (QP data + gradient + bounds)": median_us(s.linearise, calls),
        "d_ocp_qp_set_all (ctypes)": median_us(qp.set_all, calls),
        "d_ocp_qp_sol_set_all (ctypes)": median_us(qp.set_solution, calls),
        "d_ocp_qp_sol_get_all (ctypes)": median_us(qp.get_all, calls),
        "LQ shortcut's Riccati solve (compiled CasADi, 40 intervals)": median_us(s._lq, calls),
        "re-check (compiled CasADi)": median_us(s._check_qp, calls),
        "empty ctypes call (get_status)": median_us(lambda: lib.d_ocp_qp_ipm_get_status(qp.ws, ctypes.byref(status)), calls),
    }

    def warm_solve(level=QP_WARM_START):
        qp.set_solution()
        qp.set_warm_start(level)
        qp.solve()

    res[f"HPIPM warm-started solve (as in the loop: level {QP_WARM_START})"] = median_us(warm_solve, calls)
    res["HPIPM warm-started solve, level 2 (before the hot start)"] = median_us(lambda: warm_solve(2), calls)
    for it in (1, 2, 3, 4):
        lib.d_ocp_qp_ipm_arg_set_iter_max(ctypes.byref(ctypes.c_int(it)), qp.arg)

        def cold(it=it):
            qp.set_warm_start(0)
            qp.solve()

        res[f"HPIPM cold, {it} interior-point iteration(s)"] = median_us(cold, max(calls // 4, 1))
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=2000, help="calls per timed piece (median reported)")
    args = ap.parse_args()
    load = os.getloadavg()[0]
    res = profile(args.calls)
    print(f"one real-time NMPC step, piece by piece (median of {args.calls} calls, us; load average {load:.2f} "
          f"-> {os.getloadavg()[0]:.2f} on {os.cpu_count()} cpus)")
    for k, v in res.items():
        print(f"  {k:<58} {v:8.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
