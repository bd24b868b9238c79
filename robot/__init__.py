"""The robot description: ``quad_payload.urdf`` and ``params.toml``, located on disk."""

from pathlib import Path

ROBOT_DIR = Path(__file__).resolve().parent
URDF_PATH = ROBOT_DIR / "quad_payload.urdf"
PARAMS_PATH = ROBOT_DIR / "params.toml"
