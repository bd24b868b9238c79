"""Position-loop controllers, by name. Each satisfies :class:`toolkit.simulate.Controller`.

``make_controller(name, scenario, system)`` builds one from a scenario's tables; the laws are
CasADi Functions built once at construction.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from toolkit.errors import QuadloadError
from toolkit.simulate import ConstantForce, Controller


def _uncontrolled(scenario, system) -> Controller:
    """Rotors off: F = 0 (the plant falls freely)."""
    return ConstantForce(np.zeros(3), name="uncontrolled")


def _hover(scenario, system) -> Controller:
    """Open-loop hover thrust: F = (M + m) g e3, no position feedback."""
    p = system.params
    return ConstantForce(np.array([0.0, 0.0, p.total_mass * p.gravity]), name="hover")


_REGISTRY: dict[str, Callable] = {"uncontrolled": _uncontrolled, "hover": _hover}
OPEN_LOOP = ("uncontrolled", "hover")


def register(name: str, factory: Callable) -> None:
    _REGISTRY[name] = factory


def controller_names() -> list[str]:
    _load_all()
    return list(_REGISTRY)


def make_controller(name: str, scenario, system) -> Controller:
    """Build controller ``name`` for ``scenario`` on ``system`` (a :class:`toolkit.system.System`)."""
    _load_all()
    if name not in _REGISTRY:
        raise QuadloadError(f"unknown controller '{name}'; valid: {', '.join(_REGISTRY)}")
    return _REGISTRY[name](scenario, system)


def _load_all() -> None:
    # the law modules register themselves on import
    from toolkit.controllers import laws  # noqa: F401
