import os
from pathlib import Path

import numpy as np
import pytest

from toolkit import interrupt
from toolkit.model.params import load_plant_params
from toolkit.plant.system import build_system

# no progress lines in the tests' captured stderr (tests that check progress set it themselves); the
# CLI subprocesses the tests start inherit it
os.environ.setdefault("QUADLOAD_PROGRESS", "0")


@pytest.fixture(autouse=True)
def _no_interrupt_left_behind():
    """A test that presses Ctrl-C (a SIGINT to this process) leaves toolkit.interrupt's flag set;
    the next test in the same process would stop at its first interrupt.check()."""
    yield
    interrupt.reset()


@pytest.fixture(scope="session")
def params():
    return load_plant_params()


@pytest.fixture(scope="session")
def system(params):
    return build_system(params, 1e-3)


@pytest.fixture
def rng():
    return np.random.default_rng(20241)


# every vehicle the model checks run on: the bundled robot/ and the second one of examples/robots
VEHICLES = {"bundled": None, "iris": Path(__file__).resolve().parents[1] / "examples" / "robots" / "iris"}


@pytest.fixture(scope="session", params=list(VEHICLES))
def vehicle(request):
    """The system of each vehicle (its URDF and params.toml), for the twin-vs-pin.aba and
    design-model-vs-multibody checks."""
    return build_system(load_plant_params(robot=VEHICLES[request.param]), 1e-3)
