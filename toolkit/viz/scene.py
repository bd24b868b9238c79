"""The meshcat scene of one or several runs, built from the URDF's own visual geometry.

Geometry comes from Pinocchio's VISUAL geometry model of ``robot/quad_payload.urdf`` (loaded with
the same translation root joint as :func:`toolkit.model.load_model`): every ``<visual>`` becomes
one meshcat mesh with the URDF's colour, placed in the frame of its parent joint (the quad's roll
joint or the payload's cable joint). Per frame only the two body nodes and the cable move, so a
recorded animation stays small.

Scene tree (meshcat paths, world frame z up, metres)::

    /meshcat/quadload/<run>/quad/<visual>        frame_body, arm_x, arm_y, rotor_1..4
    /meshcat/quadload/<run>/payload/<visual>     payload_sphere
    /meshcat/quadload/<run>/cable/rod            thin rod from the quad's centre to the payload
    /meshcat/quadload/<run>/trail/<k>            the payload's path, piece k (TRAIL_PIECE_S each)
    /meshcat/quadload/task/set_point             marker at R_d
    /meshcat/quadload/task/barrier/faces|edges   the box |R_b,i| < k_c,i, translucent

Body poses and the URDF's visuals come from :mod:`toolkit.viz.geometry`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

import meshcat.geometry as mg
import numpy as np
from meshcat.animation import Animation, AnimationClip, AnimationTrack
from meshcat.path import Path as MeshcatPath

from toolkit.errors import QuadloadError
from toolkit.model.robot import QuadPayloadModel
from toolkit.simulation.trajectory import Trajectory
from toolkit.viz.geometry import body_poses, cable_transforms, css_colour, rgb_hex, robot_visuals, rot_x

ROOT = "quadload"  # our subtree under meshcat's /meshcat
DEFAULT_FPS = 30.0  # frames per second sampled from the 1 kHz trajectory (animation and live view)
MAX_FPS = 120.0
TRAIL_PIECE_S = 0.25  # [s] the trail grows in pieces this long (one meshcat line each)
CABLE_RADIUS_M = 0.006  # drawn thickness of the cable rod (the URDF has no cable visual)
CABLE_RGB = (0.12, 0.12, 0.12)
TRAIL_RGB = (0.70, 0.90, 0.70)  # single run: a pale tint of the payload's green
SET_POINT_RGB = (0.95, 0.85, 0.10)
BARRIER_RGB = (0.45, 0.65, 0.90)
BARRIER_OPACITY = 0.10
# Comparison colours (one per run, applied to the quad body and payload); the first is the URDF's
# quad orange, the others chosen far from it, from each other and from the sky-blue background.
PALETTE = ((0.85, 0.33, 0.10), (0.55, 0.20, 0.80), (0.10, 0.62, 0.50), (0.90, 0.70, 0.05),
           (0.90, 0.20, 0.55), (0.45, 0.45, 0.45), (0.55, 0.35, 0.15), (0.10, 0.30, 0.70))
_LABEL = re.compile(r"^[A-Za-z0-9_.+-]{1,40}$")


@dataclass(frozen=True)
class RunFrames:
    """One run sampled for display at ``fps`` frames per second (plus the last sample)."""

    label: str
    time: np.ndarray  # (K,) [s]
    quad: np.ndarray  # (K, 4, 4) world pose of the quad link
    payload: np.ndarray  # (K, 4, 4) world pose of the payload link
    cable: np.ndarray  # (K, 4, 4) see cable_transforms
    payload_position: np.ndarray  # (K, 3) [m]
    status: str
    reason: str

    @property
    def n(self) -> int:
        return self.time.size


SHOW_LIMIT_M = 1e4  # positions beyond this are a numerical blow-up (and overflow the viewer's float32)


def sample_frames(traj: Trajectory, fps: float, label: str) -> RunFrames:
    """Samples of ``traj`` at t = k / fps (nearest logged sample), ending with its last finite sample.

    A run that stopped on a non-finite state, or blew up past :data:`SHOW_LIMIT_M`, is shown up to
    its last sample before that.
    """
    t = np.asarray(traj.t, float)
    qp, qe, pp = traj.quad_position, traj.quad_euler, np.asarray(traj.payload_position)
    al, be = traj.alpha, traj.beta
    with np.errstate(invalid="ignore"):
        finite = (np.isfinite(qe).all(1) & np.isfinite(al) & np.isfinite(be)
                  & (np.abs(qp) <= SHOW_LIMIT_M).all(1) & (np.abs(pp) <= SHOW_LIMIT_M).all(1))
    bad = np.flatnonzero(~finite)
    last = (bad[0] if bad.size else t.size) - 1
    if last < 0:
        raise QuadloadError(f"trajectory '{label}' has no finite sample to show")
    t_end = t[last] - t[0]
    times = np.arange(int(math.floor(t_end * fps + 1e-9)) + 1) / fps
    if t_end - times[-1] > 1e-9:
        times = np.append(times, t_end)
    idx = np.clip(np.searchsorted(t, t[0] + times), 0, last)
    prev = np.clip(idx - 1, 0, last)
    idx = np.where(np.abs(t[prev] - t[0] - times) < np.abs(t[idx] - t[0] - times), prev, idx)
    quad, payload = body_poses(qp[idx], qe[idx], pp[idx], al[idx], be[idx])
    return RunFrames(
        label=label, time=times, quad=quad, payload=payload, cable=cable_transforms(qp[idx], pp[idx]),
        payload_position=pp[idx].copy(), status=traj.status.value, reason=traj.reason,
    )


def _check_k_c(k_c) -> np.ndarray:
    try:
        arr = np.asarray(k_c, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise QuadloadError(f"k_c = {k_c!r} must be 3 numbers [m]") from None
    if arr.size != 3 or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        shown = "[" + ", ".join(f"{x:g}" for x in arr) + "]"
        raise QuadloadError(f"k_c = {shown} must be 3 finite numbers > 0 [m] (the barrier box |R_b,i| < k_c,i)")
    return arr


def check_fps(fps: float) -> float:
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not (0 < fps <= MAX_FPS):
        raise QuadloadError(f"fps = {fps!r} is out of range: must be > 0 and <= {MAX_FPS:g} frames per second")
    return float(fps)


class Scene:
    """The runs, the set point and the barrier box, drawn into any meshcat Visualizer.

    ``runs`` is a sequence of (label, trajectory); labels name the scene paths (letters, digits,
    ``_ . + -``) and the legend. One run keeps the URDF's colours; several get one palette
    colour each on the quad body and the payload. All runs must share the set point.
    """

    def __init__(self, runs: Sequence[tuple[str, Trajectory]], k_c, fps: float = DEFAULT_FPS,
                 model: QuadPayloadModel | None = None):
        self.fps = check_fps(fps)
        self.k_c = _check_k_c(k_c)
        runs = list(runs)
        if not runs:
            raise QuadloadError("no trajectory to show: give at least one")
        if len(runs) > len(PALETTE):
            raise QuadloadError(f"{len(runs)} trajectories to compare; at most {len(PALETTE)} (one colour each)")
        labels = [label for label, _ in runs]
        for label in labels:
            if not isinstance(label, str) or not _LABEL.match(label):
                raise QuadloadError(f"run label {label!r} must be 1-40 letters, digits or _ . + - (it names a scene path)")
        if len(set(labels)) != len(labels) or "task" in labels:
            raise QuadloadError(f"run labels {labels} must be distinct and not 'task'")
        sp = np.asarray(runs[0][1].set_point, float)
        for label, traj in runs[1:]:
            if not np.allclose(traj.set_point, sp, atol=1e-9):
                raise QuadloadError(f"run '{label}' has set point {list(traj.set_point)}, run '{labels[0]}' "
                                    f"{list(sp)}: compare runs of one task")
        self.set_point = sp
        self.parts = robot_visuals(model)
        self.runs = [sample_frames(traj, self.fps, label) for label, traj in runs]
        self.compare = len(runs) > 1
        self.piece_frames = max(1, int(round(TRAIL_PIECE_S * self.fps)))

    # --- layout -------------------------------------------------------------------------------
    @staticmethod
    def run_path(label: str) -> str:
        return f"{ROOT}/{label}"

    def colour(self, index: int) -> tuple[float, float, float] | None:
        """The run's colour (comparison), or None: the URDF's own colours."""
        return PALETTE[index] if self.compare else None

    def legend(self) -> list[dict[str, str]]:
        """One entry per run: label, CSS colour of its quad and payload, and how it ended."""
        out = []
        for i, run in enumerate(self.runs):
            quad_rgb = self.colour(i) or self._part_rgb("quad")
            out.append({"label": run.label, "colour": css_colour(quad_rgb), "status": run.status})
        return out

    def _part_rgb(self, body: str) -> tuple[float, float, float]:
        first = next(p for p in self.parts if p.body == body)
        return first.rgba[:3]

    def trail_pieces(self, run: RunFrames) -> list[tuple[int, int]]:
        """(first frame, last frame) of each trail piece; piece k shows from its last frame on."""
        p = self.piece_frames
        return [(a, min(a + p, run.n - 1)) for a in range(0, max(run.n - 1, 1), p)]

    def object_paths(self) -> list[str]:
        """Every path (under /meshcat) that holds a drawn object."""
        out = [f"{ROOT}/task/set_point", f"{ROOT}/task/barrier/faces", f"{ROOT}/task/barrier/edges"]
        for run in self.runs:
            base = self.run_path(run.label)
            out += [f"{base}/{p.body}/{p.name}" for p in self.parts]
            out.append(f"{base}/cable/rod")
            out += [f"{base}/trail/{k:03d}" for k in range(len(self.trail_pieces(run)))]
        return out

    def duration(self) -> float:
        return max(float(run.time[-1]) for run in self.runs)

    def camera(self) -> dict[str, list[float]]:
        """A view of everything that moves: orbit target and eye [m, world], and a suggested far plane."""
        pts = np.vstack([np.vstack([r.quad[:, :3, 3], r.payload_position]) for r in self.runs] + [self.set_point[None, :]])
        lo, hi = pts.min(0), pts.max(0)
        centre = 0.5 * (lo + hi)
        radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1.0)
        direction = np.array([-0.45, -1.0, 0.55])
        eye = centre + 1.4 * radius * direction / np.linalg.norm(direction)
        return {"target": centre.tolist(), "eye": eye.tolist()}

    # --- drawing --------------------------------------------------------------------------------
    def draw(self, vis) -> None:
        """Create every object (at frame 0) in ``vis``, a meshcat Visualizer rooted at /meshcat."""
        task = vis[f"{ROOT}/task"]
        marker = mg.Mesh(mg.Sphere(0.06), mg.MeshPhongMaterial(color=rgb_hex(SET_POINT_RGB), opacity=0.85))
        _uuids(marker, f"{ROOT}/task/set_point")
        task["set_point"].set_object(marker)
        task["set_point"].set_transform(_translation(self.set_point))
        faces = mg.Mesh(mg.Box((2 * self.k_c).tolist()), mg.MeshPhongMaterial(
            color=rgb_hex(BARRIER_RGB), opacity=BARRIER_OPACITY, side=1, depthWrite=False))  # side=1: back faces
        _uuids(faces, f"{ROOT}/task/barrier/faces")
        task["barrier/faces"].set_object(faces)
        edges = mg.LineSegments(mg.PointsGeometry(_box_edges(self.k_c)),
                                mg.LineBasicMaterial(color=rgb_hex(BARRIER_RGB), opacity=0.6))
        _uuids(edges, f"{ROOT}/task/barrier/edges")
        task["barrier/edges"].set_object(edges)
        for i, run in enumerate(self.runs):
            self._draw_run(vis[self.run_path(run.label)], run, self.colour(i))
            self.show_frame(vis, i, 0)

    def _draw_run(self, node, run: RunFrames, colour) -> None:
        base = self.run_path(run.label)
        for p in self.parts:
            rgba = p.rgba
            if colour is not None and p.name in ("frame_body", "payload_sphere"):
                rgba = (*colour, p.rgba[3])
            obj = mg.Mesh(p.geometry, mg.MeshPhongMaterial(color=rgb_hex(rgba), opacity=rgba[3]))
            _uuids(obj, f"{base}/{p.body}/{p.name}")
            node[f"{p.body}/{p.name}"].set_object(obj)
            node[f"{p.body}/{p.name}"].set_transform(p.placement)
        rod = mg.Mesh(mg.Cylinder(1.0, CABLE_RADIUS_M), mg.MeshPhongMaterial(color=rgb_hex(colour or CABLE_RGB)))
        _uuids(rod, f"{base}/cable/rod")
        node["cable/rod"].set_object(rod)
        # the unit rod from (0,0,0) to (0,0,-1): centre it at z = -1/2 and turn three.js' y axis onto z
        node["cable/rod"].set_transform(_translation([0.0, 0.0, -0.5]) @ rot_x(math.pi / 2))
        trail_rgb = colour or TRAIL_RGB
        for k, (a, b) in enumerate(self.trail_pieces(run)):
            pts = run.payload_position[a:b + 1].T.astype(np.float32)
            line = mg.Line(mg.PointsGeometry(pts), mg.LineBasicMaterial(color=rgb_hex(trail_rgb)))
            _uuids(line, f"{base}/trail/{k:03d}")
            node[f"trail/{k:03d}"].set_object(line)
            node[f"trail/{k:03d}"].set_property("visible", False)

    def show_frame(self, vis, run_index: int, k: int) -> None:
        """Live view: move run ``run_index``'s bodies and cable to frame ``k`` (trail: see trail_visible)."""
        run = self.runs[run_index]
        node = vis[self.run_path(run.label)]
        node["quad"].set_transform(run.quad[k])
        node["payload"].set_transform(run.payload[k])
        node["cable"].set_transform(run.cable[k])

    def trail_visible(self, run_index: int, k: int) -> np.ndarray:
        """Which trail pieces show at frame ``k`` (a piece shows once its last point is past)."""
        run = self.runs[run_index]
        return np.array([b <= k for _, b in self.trail_pieces(run)], dtype=bool)

    def animation(self) -> Animation:
        """The meshcat Animation of every run (keyframes at the sampled frames, ``fps`` per second)."""
        anim = Animation(default_framerate=self.fps)
        root = _PathOnly(("meshcat",))
        # every clip ends on the scene's last frame (a run that stopped early holds its last pose),
        # so the clips stay in step when the animation loops
        end = self.duration() * self.fps
        for run in self.runs:
            base = self.run_path(run.label)
            keys = [(float(run.time[k] * self.fps), k) for k in range(run.n)]  # keyframe times are in frames
            if keys[-1][0] < end - 1e-6:
                keys.append((end, run.n - 1))
            frames, rows = [f for f, _ in keys], [k for _, k in keys]
            if any(b < a for a, b in zip(frames, frames[1:])):
                raise QuadloadError(f"run '{run.label}': its frame times decrease (the trajectory's time must not)")
            # the tracks meshcat's frame-by-frame set_transform builds (position, then quaternion;
            # the cable's scale after), filled at once: the same values (tests/test_viz.py)
            cable = np.array([_unscaled(m) for m in run.cable])
            scale = [[1.0, 1.0, float(np.linalg.norm(m[:3, 2]))] for m in run.cable]
            for name, poses, extra in (("quad", run.quad, None), ("payload", run.payload, None), ("cable", cable, scale)):
                clip = anim.clips.setdefault(root.path.append(f"{base}/{name}"), AnimationClip(fps=anim.default_framerate))
                tracks = [("position", "vector3", list(poses[:, :3, 3])), ("quaternion", "quaternion", list(js_quaternions(poses)))]
                for prop, jstype, values in tracks + ([("scale", "vector3", extra)] if extra is not None else []):
                    track = clip.tracks.setdefault(prop, AnimationTrack(prop, jstype))
                    track.frames.extend(frames)
                    track.values.extend([list(values[k]) for k in rows])
            for j, (_, b) in enumerate(self.trail_pieces(run)):
                piece = f"{base}/trail/{j:03d}"
                for frame_no, shown in ((0.0, b == 0), (float(run.time[b] * self.fps), True), (end, True)):
                    with anim.at_frame(root, frame_no) as frame:
                        frame[piece].set_property("visible", "boolean", shown)
        return anim


def js_quaternions(poses: np.ndarray) -> np.ndarray:
    """(n, 4) quaternions [x, y, z, w] of (n, 4, 4) homogeneous poses: meshcat's
    ``animation.js_quaternion`` (transformations.quaternion_from_matrix, the eigenvector of
    Bar-Itzhack's K with the largest eigenvalue, w >= 0) for every pose in one batched ``eigh``;
    the same numbers as its per-matrix calls (tests/test_viz.py)."""
    M = np.asarray(poses, dtype=np.float64)[:, :4, :4]
    m = {(i, j): M[:, i, j] for i in range(3) for j in range(3)}
    z = np.zeros(len(M))
    K = np.stack([
        np.stack([m[0, 0] - m[1, 1] - m[2, 2], z, z, z], axis=-1),
        np.stack([m[0, 1] + m[1, 0], m[1, 1] - m[0, 0] - m[2, 2], z, z], axis=-1),
        np.stack([m[0, 2] + m[2, 0], m[1, 2] + m[2, 1], m[2, 2] - m[0, 0] - m[1, 1], z], axis=-1),
        np.stack([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1], m[0, 0] + m[1, 1] + m[2, 2]], axis=-1),
    ], axis=-2)
    K /= 3.0
    w, V = np.linalg.eigh(K)
    q = V[np.arange(len(M)), :, np.argmax(w, axis=-1)][:, [3, 0, 1, 2]]  # (w, x, y, z), as quaternion_from_matrix
    q[q[:, 0] < 0.0] *= -1.0
    return q[:, [1, 2, 3, 0]]


class _PathOnly:
    """What Animation.at_frame needs of a Visualizer: its path."""

    def __init__(self, parts: tuple[str, ...]):
        self.path = MeshcatPath(parts)


def _unscaled(m: np.ndarray) -> np.ndarray:
    out = m.copy()
    out[:3, :3] /= np.maximum(np.linalg.norm(m[:3, :3], axis=0), 1e-12)[None, :]  # a zero-length cable keeps its axis
    return out


def _translation(p) -> np.ndarray:
    out = np.eye(4)
    out[:3, 3] = p
    return out


def _box_edges(k_c: np.ndarray) -> np.ndarray:
    """(3, 24) float32 end points of the 12 edges of the box [-k_c, k_c]."""
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float) * k_c
    pairs = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
    return np.array([corners[i] for pair in pairs for i in pair], dtype=np.float32).T


def _uuids(obj: mg.Object, path: str) -> None:
    """Deterministic ids (meshcat draws random ones): the same scene lowers to the same bytes."""
    obj.uuid = f"{path}#object"
    obj.geometry.uuid = f"{path}#geometry"
    obj.material.uuid = f"{path}#material"
