"""``quadload bench``: the benchmarks (each a module of :mod:`toolkit.bench`). Every option is
range-checked here, before any benchmark starts."""

from __future__ import annotations

import importlib
import os
from pathlib import Path

from toolkit.errors import QuadloadError
from toolkit.validate import Number, argument

BENCHMARKS = {"plant": "toolkit.bench", "verify": "toolkit.bench", "design": "toolkit.bench",
              "nmpc": "toolkit.bench.nmpc", "compiled": "toolkit.bench.compiled", "campaign": "toolkit.bench.campaign",
              "campaign-phases": "toolkit.bench.campaign_phases"}
RANGES = {"seconds": Number(0.0, 3600.0, low_open=True), "rollout_seconds": Number(0.0, 3600.0, low_open=True),
          "repeats": Number(1, 1000, integer=True), "rollouts": Number(1, 10_000_000, integer=True),
          "workers": Number(1, 256, integer=True), "campaign": Number(0, 10_000_000, integer=True),
          "samples": Number(1, 10_000_000, integer=True), "full_samples": Number(1, 10_000_000, integer=True), "design_samples": Number(1, 10_000_000, integer=True)}


def run(args) -> int:
    for name, rule in RANGES.items():
        if hasattr(args, name):
            setattr(args, name, argument(name.replace("_", "-"), getattr(args, name), rule))
    if args.json_path is not None:
        check_json_path(args.json_path)
    # start-up: a benchmark imports only its own dependencies
    return importlib.import_module(BENCHMARKS[args.what]).main(args)


def check_json_path(text: str) -> Path:
    """``--json F``: a file path whose directory exists and is writable (F itself may exist: it is merged)."""
    path = Path(text).expanduser()
    if not text.strip():
        raise QuadloadError("--json is empty: give a file path")
    if path.is_dir():
        raise QuadloadError(f"--json {text} is a directory; give a file path")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise QuadloadError(f"--json {text}: the directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise QuadloadError(f"--json {text}: the directory {parent} is not writable")
    return path
