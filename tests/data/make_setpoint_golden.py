"""Write ``setpoint_golden-<class>.npz``: set-point runs recorded *before* reference tracking existed.

Generated on a checkout without reference tracking (commit 1aab807: main 0118f63 with the NMPC's
reset fix, whose warm start no longer reads HPIPM slacks a previous solve left; every other entry
equals the record first taken at c18a83d to the bit, and the four CasADi laws equal f30b7ad's): Cases 1 and 2, 2 s, every CasADi law on both loops, and the
laws main added since, ``proposed+cbf`` and ``nmpc``, on the reference loop (the filtered loop
takes minutes to compile); the observation and force command every 25th plant step (and the
full last row). ``tests/test_reference.py`` checks that today's code, with a constant reference,
gives the same numbers to 1e-12. Re-running this script on a later commit overwrites the record
with that commit's numbers (and defeats its purpose): do it only on a checkout without the
change under test, e.g.

    numerics=$(.venv/bin/python -c 'from toolkit.codegen import numerics_class; print(numerics_class())')
    git worktree add --detach /tmp/golden-main 1aab807 && mkdir -p /tmp/golden-main/tests/data
    cp tests/data/make_setpoint_golden.py /tmp/golden-main/tests/data/
    (cd /tmp/golden-main && PYTHONPATH=$PWD $OLDPWD/.venv/bin/python tests/data/make_setpoint_golden.py $numerics)
    cp /tmp/golden-main/tests/data/setpoint_golden-$numerics.npz tests/data/

(PYTHONPATH: that checkout's toolkit, not the one the venv's editable install points at).

A change that moves the NMPC's numbers on purpose is applied to that checkout before recording,
and the record keeps its diff (``patch``) and the HPIPM warm start level it ran with
(``nmpc_qp_warm_start``): since the hot start (warm start 3), after ``git worktree add`` above,

    git -C /tmp/golden-main apply $PWD/tests/data/setpoint_golden-hot-start.patch

(the change of ``toolkit/laws/nmpc/ocp_sqp.py`` that made the hot start, against 1aab807's file);
since the LQ shortcut (``nmpc_lq_shortcut``: a QP without an active inequality answered by an
exact Riccati solve before HPIPM), instead of that patch

    git -C /tmp/golden-main apply $PWD/tests/data/setpoint_golden-lq-shortcut.patch

(the hot start and the shortcut: ``toolkit/laws/nmpc`` of the branch that made the shortcut
applied on top of the hot-start patch, against 1aab807's files).
``tests/test_reference.py`` compares a law's runs with the record of its own level only when the
record ran the NMPC with today's warm start level, and otherwise with another level's record that
did, at the cross-level tolerance. The last
bits of these numbers depend on the CPU's micro-architecture level (``toolkit.codegen.numerics_class``:
OpenBLAS, NumPy and BLASFEO choose kernels at run time), so there is one record per level, named
by it; the test compares to 1e-12 against its own level's record and, on a level without one,
to the measured spread between levels (tests/test_reference.py).
"""

from __future__ import annotations

import functools
import subprocess
import sys
from pathlib import Path

import numpy as np

from toolkit.compiled import rollout
from toolkit.simulation.run import run_scenario
from toolkit.simulation.scenario import load_scenario

CASES = ("case1", "case2")
LAWS = ("proposed", "energy", "pid", "lqr")
REFERENCE_ONLY = ("proposed+cbf", "nmpc")  # the reference loop alone
EVERY = 25


def record(traj) -> np.ndarray:
    rows = np.r_[np.arange(0, traj.t.size, EVERY), traj.t.size - 1]
    return np.hstack([traj.obs[rows], traj.force_command[rows]])


def main(numerics: str) -> None:
    """``numerics``: this machine's :func:`toolkit.codegen.numerics_class` (the old checkout has none)."""
    OUT = Path(__file__).with_name(f"setpoint_golden-{numerics}.npz")
    git = functools.partial(subprocess.run, capture_output=True, text=True, cwd=Path(__file__).parents[2])
    commit = git(["git", "rev-parse", "HEAD"]).stdout.strip()
    patch = git(["git", "diff", "HEAD", "--", "toolkit"]).stdout
    from toolkit.laws.nmpc import ocp_sqp  # the checkout's (PYTHONPATH)

    out = {"commit": np.array(commit), "numerics": np.array(numerics), "patch": np.array(patch),
           "nmpc_qp_warm_start": np.array(ocp_sqp.QP_WARM_START),
           "nmpc_lq_shortcut": np.array(bool(getattr(ocp_sqp, "QP_LQ_SHORTCUT", False)))}
    for case in CASES:
        sc = load_scenario(case, ["duration_s=2"])
        for law in LAWS:
            out[f"reference/{case}/{law}"] = record(run_scenario(sc, law))
            out[f"compiled/{case}/{law}"] = record(rollout(sc, law).trajectory)
        for law in REFERENCE_ONLY:
            out[f"reference/{case}/{law}"] = record(run_scenario(sc, law))
    np.savez_compressed(OUT, **out)
    print(f"wrote {OUT} ({OUT.stat().st_size / 1024:.0f} KiB) at {commit}{' with a patch' if patch else ''}")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit("usage: make_setpoint_golden.py NUMERICS_CLASS (see the module docstring)")
    main(sys.argv[1])
