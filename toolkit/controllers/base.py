"""A controller whose law is a CasADi Function, integrated at the position-loop rate.

The law is ``law(obs, z, p) -> (F, z_dot)``: observation (:data:`toolkit.state.OBS`), internal
state z (estimates, integrators), parameter vector p (gains, set point, model constants) ->
force command F [N, world] and dz/dt. The wrapper holds z and advances it by forward Euler over
one control period, then clips it to its bounds (the discrete form of the law's projection).
The compiled closed loop (toolkit.compiled) composes the same Function.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import casadi as ca
import numpy as np

from toolkit.buffers import bind
from toolkit.errors import QuadloadError
from toolkit.simulate import ControllerStop, ExitStatus


class CasadiLawController:
    """Wraps a law Function as a :class:`toolkit.simulate.Controller`.

    ``domain(obs) -> reason | None`` stops the run (ControllerStop, CONSTRAINT_VIOLATED) where the
    law is undefined; ``domain_margin(obs, p) -> margins`` is the same test as a CasADi Function
    (inside exactly where every margin > 0), for the compiled loop.
    """

    def __init__(
        self,
        name: str,
        law: ca.Function,
        p: np.ndarray,
        z0: np.ndarray,
        dt: float,
        z_names: Sequence[str] = (),
        z_lower: np.ndarray | None = None,
        z_upper: np.ndarray | None = None,
        domain: Callable[[np.ndarray], str | None] | None = None,
        logged: Sequence[str] | None = None,
        domain_margin: ca.Function | None = None,
    ):
        self.name, self.law, self.dt = name, law, float(dt)
        self.p = np.asarray(p, dtype=float).copy()
        self.z0 = np.asarray(z0, dtype=float).copy()
        nz = self.z0.size
        self.z_names = tuple(z_names)
        if len(self.z_names) != nz:
            raise ValueError("z_names must name every internal state")
        self.z_lower = np.full(nz, -np.inf) if z_lower is None else np.asarray(z_lower, float)
        self.z_upper = np.full(nz, np.inf) if z_upper is None else np.asarray(z_upper, float)
        self.domain = domain
        # the same domain as a CasADi Function (obs, p) -> margins, inside where every margin > 0:
        # the compiled closed loop (toolkit.compiled) evaluates it in its Function
        if domain_margin is not None and domain is None:
            raise ValueError("domain_margin needs the domain check it mirrors")
        self.domain_margin = domain_margin
        self.signal_names = tuple(self.z_names if logged is None else logged)
        self._log_idx = [self.z_names.index(n) for n in self.signal_names]
        # buffers: one law evaluation costs about 0.3 us of call overhead
        self._obs, self._z = np.zeros(law.size1_in(0)), self.z0.copy()
        self._F, self._zdot = np.zeros(3), np.zeros(max(nz, 0))
        self._keep: list = []
        self._eval = bind(law, [self._obs, self._z, self.p], [self._F, self._zdot], self._keep)

    def reset(self) -> None:
        self._z[:] = self.z0

    @property
    def z(self) -> np.ndarray:
        return self._z.copy()

    def __call__(self, t: float, obs: np.ndarray) -> np.ndarray:
        if self.domain is not None:
            problem = self.domain(obs)
            if problem is not None:
                raise ControllerStop(ExitStatus.CONSTRAINT_VIOLATED, problem)
        self._obs[:] = obs
        self._eval()
        if self._z.size:
            np.clip(self._z + self.dt * self._zdot, self.z_lower, self.z_upper, out=self._z)
        return self._F.copy()

    def signals(self) -> np.ndarray:
        return self._z[self._log_idx]


def gains(table, section: str, key: str, n: int, low: float = 0.0, strict: bool = True,
          high: float = math.inf) -> np.ndarray:
    """A gain vector from a scenario table, checked: each entry > low (or >= low), < high."""
    value = table.get(key)
    name = f"{section}.{key}"
    if value is None:
        raise QuadloadError(f"scenario is missing '{name}' ({n} numbers)")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value] * n if n > 1 else [value]
    if not isinstance(value, list) or len(value) != n:
        raise QuadloadError(f"scenario '{name}' = {value!r} must be a list of {n} numbers")
    out = np.zeros(n)
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise QuadloadError(f"scenario '{name}[{i}]' = {v!r} is not a finite number")
        ok = (v > low if strict else v >= low) and v < high
        if not ok:
            rng = f"{'>' if strict else '>='} {low:g}" + (f" and < {high:g}" if high < math.inf else "")
            raise QuadloadError(f"scenario '{name}[{i}]' = {v:g} is out of range: must be {rng}")
        out[i] = float(v)
    return out


def check_keys(table, section: str, allowed: Sequence[str]) -> None:
    for key in table:
        if key not in allowed:
            raise QuadloadError(f"unknown scenario key '{section}.{key}'; valid: {', '.join(allowed)}")
