"""Recorded animations: one self-contained HTML file per run, or one comparing several runs.

The file is meshcat's viewer with the scene and a meshcat ``Animation`` embedded, the same thing
``Visualizer.static_html()`` returns, but produced without starting a meshcat server (no
subprocess, no ports): the scene's commands are lowered and msgpack-packed here, exactly as the
server would store them, and inlined with the viewer's JavaScript. Opening it needs no server and
no network.

Frames are sampled at ``fps`` (default 30 per second, :data:`toolkit.viz.scene.DEFAULT_FPS`) from
the 1 kHz trajectory; floats are packed in single precision (7 significant digits, 1 um at 10 m).
A 30 s run is about 1.3 MB (Case 1 with the proposed controller: 1,331,778 bytes, 901 frames),
of which 0.85 MB is meshcat's viewer; each further run in a comparison adds about 0.46 MB.
Files are written whole or not at all (:func:`toolkit.simulate.atomic_write`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import msgpack
import umsgpack
from meshcat import Visualizer
from meshcat.commands import SetAnimation

from toolkit.errors import QuadloadError
from toolkit.io import atomic_write
from toolkit.simulation.trajectory import Trajectory
from toolkit.viz.page import render_page
from toolkit.viz.scene import DEFAULT_FPS, ROOT, Scene

HELP_NOTE = "drag: orbit, right-drag: pan, scroll: zoom; Open Controls > Animations: play, pause, scrub"


def _ext(obj):
    """msgpack's form of meshcat's umsgpack.Ext (its numpy arrays)."""
    if isinstance(obj, umsgpack.Ext):
        return msgpack.ExtType(obj.type, obj.data)
    raise TypeError(f"cannot pack {type(obj).__name__}")


class CommandRecorder:
    """A meshcat window that keeps every command, msgpack-packed, instead of sending it.

    Packed by msgpack's C packer to the bytes meshcat's own ``umsgpack.packb(...,
    force_float_precision=...)`` gives (tests/test_viz.py compares them on a whole scene);
    umsgpack is pure Python, and packing was half of writing a comparison page."""

    def __init__(self, float_precision: str = "single"):
        if float_precision not in ("single", "double"):
            raise QuadloadError(f"float_precision = {float_precision!r} must be 'single' or 'double'")
        self.commands: list[bytes] = []
        self.float_precision = float_precision
        self._packer = msgpack.Packer(use_single_float=float_precision == "single", use_bin_type=True, default=_ext)

    def send(self, command) -> None:
        self.commands.append(self._packer.pack(command.lower()))

    def visualizer(self) -> Visualizer:
        return Visualizer(window=self)


def run_label(traj: Trajectory, default: str = "run") -> str:
    """A scene label for ``traj``: its controller's name, with characters a path cannot hold replaced."""
    name = str(traj.meta.get("controller") or default)
    return re.sub(r"[^A-Za-z0-9_.+-]", "_", name)[:40] or default


def page_config(scene: Scene, title: str, live: bool) -> dict:
    """What the page's script needs (see :mod:`toolkit.viz.page`); tests read it back."""
    return {
        "title": title, "live": live, "root": ROOT, "camera": scene.camera(), "duration": scene.duration(),
        "fps": scene.fps, "legend": scene.legend(), "paths": scene.object_paths(),
        "runs": [r.label for r in scene.runs], "set_point": scene.set_point.tolist(), "k_c": scene.k_c.tolist(),
    }


def animation_html(scene: Scene, title: str, loop: bool = False) -> str:
    """The static page for ``scene``: play once and hold the last frame, or ``loop`` for ever."""
    if not isinstance(title, str):
        raise QuadloadError(f"title = {title!r} must be a string")
    rec = CommandRecorder()
    vis = rec.visualizer()
    scene.draw(vis)
    rec.send(SetAnimation(scene.animation(), play=True, repetitions=math.inf if loop else 1))
    return render_page(title, page_config(scene, title, live=False), scene.legend(), HELP_NOTE, rec.commands)


def _write(page: str, path: Path) -> Path:
    path = Path(path)
    atomic_write(path, lambda tmp: tmp.write_text(page, encoding="utf-8"))
    return path


def write_animation(traj: Trajectory, path: Path | str, k_c, title: str, fps: float = DEFAULT_FPS,
                    loop: bool = False) -> Path:
    """Write the self-contained HTML animation of one run; return its path.

    ``k_c`` [m] draws the barrier box |R_b,i| < k_c,i; ``fps`` frames per second are sampled.
    The run keeps the URDF's colours (quad body orange, payload green).
    """
    scene = Scene([(run_label(traj), traj)], k_c, fps)
    return _write(animation_html(scene, title, loop), path)


def write_comparison(runs: Sequence[tuple[str, Trajectory]] | Mapping[str, Trajectory], path: Path | str, k_c,
                     title: str, fps: float = DEFAULT_FPS, loop: bool = False) -> Path:
    """Write one HTML animation of several runs of one task, overlaid in the same world frame.

    ``runs`` maps a label (e.g. the controller's name) to its trajectory, in legend order. Each run
    gets its own colour on the quad body and the payload; the legend names them and how each run
    ended. All runs must share the set point; ``k_c`` [m] is the barrier box they are judged by.
    """
    items = list(runs.items()) if isinstance(runs, Mapping) else list(runs)
    scene = Scene(items, k_c, fps)
    return _write(animation_html(scene, title, loop), path)
