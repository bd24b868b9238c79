"""The viewer without a browser: trajectory files, scene geometry against Pinocchio, the recorded
animation (paths, colours, keyframes, size), the live server's ports and the real-time player."""

import json
import socket
import urllib.request
import zipfile

import meshcat.transformations as mtf
import numpy as np
import pinocchio as pin
import psutil
import pytest
import umsgpack

from toolkit.cli import main
from toolkit.errors import QuadloadError
from toolkit.model.layouts import OBS
from toolkit.simulation.run import run_scenario
from toolkit.simulation.scenario import load_scenario
from toolkit.simulation.trajectory import NPZ_ARRAYS, load_trajectory, save_trajectory
from toolkit.viz import write_animation, write_comparison
from toolkit.viz.animation import CommandRecorder, animation_html
from toolkit.viz.geometry import body_poses, cable_transforms, rgb_hex, robot_visuals
from toolkit.viz.live import LiveServer, Player
from toolkit.viz.page import render_page
from toolkit.viz.scene import PALETTE, ROOT, Scene

REQUIRED = list(NPZ_ARRAYS) + ["state", "obs_rates", "status", "reason", "meta_json"]
MB = 1024 * 1024


@pytest.fixture(scope="module")
def short_run(system):
    return run_scenario(load_scenario("case1", ["duration_s=1"]), "proposed", system)


@pytest.fixture(scope="module")
def short_npz(tmp_path_factory, short_run):
    return save_trajectory(short_run, tmp_path_factory.mktemp("traj") / "trajectory.npz")


def _rewrite(src, dst, drop=(), replace=None):
    with np.load(src) as data:
        arrays = {k: data[k] for k in data.files if k not in drop}
    arrays.update(replace or {})
    with open(dst, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    return dst


# --- trajectory files ------------------------------------------------------------------------------

def test_load_trajectory_round_trip(short_run, short_npz):
    back = load_trajectory(short_npz)
    for name, arr in short_run.arrays().items():
        np.testing.assert_array_equal(back.arrays()[name], arr, err_msg=name)
    np.testing.assert_array_equal(back.state, short_run.state)
    np.testing.assert_array_equal(back.obs, short_run.obs)
    assert back.status is short_run.status and back.reason == short_run.reason
    assert back.meta == json.loads(json.dumps(short_run.meta))
    assert back.layout.state.fields == short_run.layout.state.fields and back.layout.pos == short_run.layout.pos


def test_load_trajectory_missing_file(tmp_path):
    with pytest.raises(QuadloadError, match=r"trajectory file .*nope\.npz not found"):
        load_trajectory(tmp_path / "nope.npz")


def test_load_trajectory_truncated(short_npz, tmp_path):
    raw = short_npz.read_bytes()
    for keep in (0.1, 0.5, 0.97):
        cut = tmp_path / f"cut{keep}.npz"
        cut.write_bytes(raw[: int(len(raw) * keep)])
        with pytest.raises(QuadloadError, match=rf"trajectory file {cut} is not a readable \.npz file"):
            load_trajectory(cut)


def test_load_trajectory_damaged_array_names_it(short_npz, tmp_path):
    # flip bytes inside one member's compressed data: the archive opens, that array does not read
    raw = bytearray(short_npz.read_bytes())
    with zipfile.ZipFile(short_npz) as zf:
        off = zf.getinfo("payload_position.npy").header_offset
    name_len, extra_len = (int.from_bytes(raw[off + i:off + i + 2], "little") for i in (26, 28))
    start = off + 30 + name_len + extra_len + 40  # 40 bytes into the member's compressed data
    raw[start:start + 64] = bytes(64)
    bad = tmp_path / "damaged.npz"
    bad.write_bytes(bytes(raw))
    with pytest.raises(QuadloadError, match=rf"trajectory file {bad}: array 'payload_position' cannot be read"):
        load_trajectory(bad)


@pytest.mark.parametrize("name", REQUIRED)
def test_load_trajectory_lacks_array(short_npz, tmp_path, name):
    path = _rewrite(short_npz, tmp_path / "lacks.npz", drop=(name,))
    with pytest.raises(QuadloadError, match=rf"trajectory file {path} lacks the array '{name}'"):
        load_trajectory(path)


@pytest.mark.parametrize("name, value, message", [
    ("payload_position", np.zeros((1001, 2)), r"array 'payload_position' must be a float array of shape \(1001, 3\)"),
    ("t", np.zeros(1001), r"array 't' must be finite and strictly increasing"),
    ("state", np.zeros((5, 22)), r"array 'state' must be a float array of shape \(1001, 22\)"),
    ("status", np.array("exploded"), r"array 'status' = 'exploded' is not one of finished"),
    ("meta_json", np.array("{not json"), r"array 'meta_json' is not valid JSON"),
    ("obs_rates", np.ones((1001, 2)), r"array 'obs_rates' must be a float array of shape \(1001, 6\)"),
    ("L_hat", np.zeros(7), r"array 'L_hat' \(a signal\) must have one row per sample"),
])
def test_load_trajectory_bad_array(short_npz, tmp_path, name, value, message):
    path = _rewrite(short_npz, tmp_path / "bad.npz", replace={name: value})
    with pytest.raises(QuadloadError, match=rf"trajectory file {path}: {message}"):
        load_trajectory(path)


def test_load_trajectory_not_an_archive(tmp_path):
    text = tmp_path / "notes.npz"
    text.write_text("hello")
    with pytest.raises(QuadloadError, match=rf"trajectory file {text} is not a readable \.npz file"):
        load_trajectory(text)
    single = tmp_path / "single.npz"
    with open(single, "wb") as fh:
        np.save(fh, np.zeros(3))
    with pytest.raises(QuadloadError, match="holds a single array"):
        load_trajectory(single)


def test_cli_view_bad_trajectory_is_one_line(short_npz, tmp_path, capsys):
    path = _rewrite(short_npz, tmp_path / "lacks.npz", drop=("cable_tension",))
    assert main(["view", "--trajectory", str(path), "--once", "--port", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(path) in err[0] and "'cable_tension'" in err[0]


@pytest.mark.parametrize("args, message", [
    (["--case", "case1", "--controller", "proposed", "--loop", "--once"], "contradict"),
    (["--case", "case1"], "needs one of --controller NAME or --compare"),
    (["--case", "case1", "--controller", "proposed", "--compare", "pid,proposed"], "needs one of --controller"),
    (["--case", "case1", "--trajectory", "x.npz"], "not both"),
    ([], "not both"),
    (["--case", "case1", "--compare", "pid,nope"], "unknown controller 'nope'"),
    (["--case", "case1", "--compare", "pid,pid"], "distinct controller names"),
    (["--case", "case1", "--controller", "proposed", "--port", "80"], "--port = 80 is out of range"),
    (["--case", "case1", "--controller", "proposed", "--speed", "0"], "--speed = 0.0 is out of range"),
    (["--case", "case1", "--controller", "proposed", "--fps", "500"], "fps = 500.0 is out of range"),
    (["--case", "case1", "--controller", "proposed", "--wait-s", "-1"], "--wait-s = -1.0 is out of range"),
    (["--case", "case1", "--controller", "proposed", "--k-c", "1,1,1"], "--k-c is for --trajectory"),
    (["--trajectory", "x.npz", "--controller", "pid"], "go with --case"),
])
def test_cli_view_bad_options(args, message, capsys):
    assert main(["view", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


# --- scene geometry ---------------------------------------------------------------------------

def test_visuals_are_the_urdfs(system):
    parts = {(p.body, p.name): p for p in robot_visuals(system.model)}
    assert set(parts) == {("quad", n) for n in ("frame_body", "arm_x", "arm_y", "rotor_1", "rotor_2", "rotor_3", "rotor_4")} | {("payload", "payload_sphere")}
    assert parts["quad", "frame_body"].rgba == (0.85, 0.33, 0.10, 1.0)  # the URDF's rgba
    assert parts["payload", "payload_sphere"].rgba == (0.15, 0.70, 0.25, 1.0)
    assert parts["quad", "rotor_3"].rgba == (0.10, 0.45, 0.85, 1.0)
    assert parts["quad", "frame_body"].geometry.lengths == pytest.approx([0.10, 0.10, 0.04])
    assert parts["payload", "payload_sphere"].geometry.radius == pytest.approx(0.05)
    rotor = parts["quad", "rotor_1"]
    assert (rotor.geometry.height, rotor.geometry.radiusTop) == pytest.approx((0.008, 0.09))
    # three.js cylinders run along their local y: it must land on the URDF's z axis, at the rotor's origin
    np.testing.assert_allclose(rotor.placement[:3, 1], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(rotor.placement[:3, 3], [0.225, 0, 0.02], atol=1e-15)


def test_scene_poses_match_pinocchio_geometry_placements(system, rng):
    """Each visual's world pose, built from the trajectory's named arrays as the scene does, equals
    Pinocchio's geometry placement oMg on the plant state (independent path: joint kinematics)."""
    model = system.model
    pm, lay = model.pin_model, model.layout
    gmodel = pin.buildGeomFromUrdf(pm, str(model.urdf_path), pin.GeometryType.VISUAL)
    data, gdata = pm.createData(), gmodel.createData()
    parts = robot_visuals(model)
    fix = mtf.rotation_matrix(np.pi / 2, [1, 0, 0])
    for _ in range(20):
        q = np.zeros(lay.nq)
        q[lay.pos] = rng.uniform(-3, 3, 3)
        q[lay.euler] = rng.uniform(-0.8, 0.8, 3) * [1, 1, 3]
        q[[lay.alpha, lay.beta]] = rng.uniform(-1.2, 1.2, 2)
        q[lay.cable] = rng.uniform(0.5, 1.5)
        y = np.concatenate([q, rng.normal(size=lay.nv), np.full(4, 1.9)])
        obs = np.array(system.twin.observe(y)).ravel()
        payload_pos = np.array(system.twin.payload(y)[0]).ravel()
        quad_T, payload_T = body_poses(obs[None, OBS.R_b], obs[None, OBS.euler], payload_pos[None, :],
                                       obs[None, OBS.alpha], obs[None, OBS.beta])
        pin.forwardKinematics(pm, data, q)
        pin.updateGeometryPlacements(pm, data, gmodel, gdata)
        for part, obj, oMg in zip(parts, gmodel.geometryObjects, gdata.oMg):
            body_T = quad_T[0] if part.body == "quad" else payload_T[0]
            expected = oMg.homogeneous @ (fix if type(obj.geometry).__name__ == "Cylinder" else np.eye(4))
            np.testing.assert_allclose(body_T @ part.placement, expected, atol=1e-9, err_msg=part.name)


def test_cable_spans_quad_centre_to_payload(rng):
    rb = rng.uniform(-3, 3, (200, 3))
    d = rng.normal(size=(200, 3))
    d[0] = [0, 0, -0.9]  # straight below
    d[1] = [0, 0, 0.7]  # straight above (degenerate axis)
    d[2] = [1e-12, 0, -1.0]
    rh = rb + d
    m = cable_transforms(rb, rh)
    np.testing.assert_allclose(m[:, :3, 3], rb, atol=1e-12)
    np.testing.assert_allclose(np.einsum("nij,j->ni", m, [0, 0, -1, 1])[:, :3], rh, atol=1e-9)
    rot = m[:, :3, :3] / np.linalg.norm(m[:, :3, :3], axis=1)[:, None, :]
    np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rot.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(m[:, :3, 2], axis=1), np.linalg.norm(d, axis=1), rtol=1e-12)


def test_frames_stop_at_the_last_finite_sample(short_run):
    import dataclasses

    obs = short_run.obs.copy()
    obs[-3:, OBS.R_b] = np.nan  # as a run that ended on a non-finite state could leave it
    broken = dataclasses.replace(short_run, obs=obs)
    (run,) = Scene([("broken", broken)], k_c=(5, 5, 2.5), fps=30).runs
    assert run.time[-1] == pytest.approx(short_run.t[-4]) and np.all(np.isfinite(run.quad))
    obs = np.full_like(short_run.obs, np.nan)
    with pytest.raises(QuadloadError, match="trajectory 'broken' has no finite sample to show"):
        Scene([("broken", dataclasses.replace(short_run, obs=obs))], k_c=(5, 5, 2.5))


def test_a_blown_up_run_animates_up_to_the_blow_up(short_run, tmp_path):
    """A run whose plant blew up (1e29 m: finite, but beyond float32 and any sense) is shown up to
    the last sample before it, and its page is written (it used to overflow the msgpack encoder)."""
    import dataclasses

    from toolkit.viz.animation import write_animation

    obs = short_run.obs.copy()
    obs[-5:, OBS.R_b] = 1.7e29
    blown = dataclasses.replace(short_run, obs=obs)
    (run,) = Scene([("blown", blown)], k_c=(5, 5, 2.5), fps=30).runs
    assert run.time[-1] == pytest.approx(short_run.t[-6]) and np.abs(run.quad).max() < 1e4
    assert write_animation(blown, tmp_path / "a.html", k_c=(5, 5, 2.5), title="blown").stat().st_size > 0


# --- the recorded animation --------------------------------------------------------------------

def _commands(scene):
    rec = CommandRecorder(float_precision="double")
    scene.draw(rec.visualizer())
    from meshcat.commands import SetAnimation

    rec.send(SetAnimation(scene.animation(), play=True, repetitions=1))
    return [umsgpack.unpackb(c) for c in rec.commands]


def test_scene_paths_and_colours(short_run):
    scene = Scene([("proposed", short_run)], k_c=(5, 5, 2.5))
    cmds = _commands(scene)
    objects = {c["path"]: c["object"] for c in cmds if c["type"] == "set_object"}
    assert set(objects) == {f"/meshcat/{p}" for p in scene.object_paths()}
    base = f"/meshcat/{ROOT}/proposed"
    for path in ("quad/frame_body", "quad/arm_x", "quad/arm_y", "quad/rotor_1", "quad/rotor_4",
                 "payload/payload_sphere", "cable/rod", "trail/000"):
        assert f"{base}/{path}" in objects, path
    assert {f"/meshcat/{ROOT}/task/set_point", f"/meshcat/{ROOT}/task/barrier/faces", f"/meshcat/{ROOT}/task/barrier/edges"} <= set(objects)
    colour = {p: objects[p]["materials"][0]["color"] for p in objects}
    assert colour[f"{base}/quad/frame_body"] == rgb_hex((0.85, 0.33, 0.10)) == 0xD9541A
    assert colour[f"{base}/payload/payload_sphere"] == rgb_hex((0.15, 0.70, 0.25)) == 0x26B240
    barrier = objects[f"/meshcat/{ROOT}/task/barrier/faces"]
    assert barrier["geometries"][0]["width"] == 10 and barrier["geometries"][0]["depth"] == 5
    assert barrier["materials"][0]["transparent"] and barrier["materials"][0]["opacity"] < 0.5
    # the trail pieces cover the payload's sampled path end to end
    n_pieces = len(scene.trail_pieces(scene.runs[0]))
    assert n_pieces == int(np.ceil((scene.runs[0].n - 1) / scene.piece_frames))


def test_animation_keyframes_carry_the_trajectory(short_run):
    scene = Scene([("proposed", short_run)], k_c=(5, 5, 2.5), fps=30)
    (anim,) = [c for c in _commands(scene) if c["type"] == "set_animation"]
    clips = {a["path"]: a["clip"] for a in anim["animations"]}
    quad = {t["name"]: t for t in clips[f"/meshcat/{ROOT}/proposed/quad"]["tracks"]}
    keys = quad[".position"]["keys"]
    assert len(keys) == 31 and keys[-1]["time"] == pytest.approx(30.0)  # frames at 30 fps for 1 s
    for key in keys:
        i = int(round(key["time"] / 30 * 1000))  # frame -> 1 kHz sample
        np.testing.assert_allclose(key["value"], short_run.quad_position[i], atol=1e-12)
    cable = {t["name"]: t for t in clips[f"/meshcat/{ROOT}/proposed/cable"]["tracks"]}
    lengths = np.linalg.norm(short_run.payload_position - short_run.quad_position, axis=1)
    np.testing.assert_allclose([k["value"][2] for k in cable[".scale"]["keys"]],
                               lengths[np.rint(np.arange(31) / 30 * 1000).astype(int)], rtol=1e-9)
    trail = {t["name"]: t for t in clips[f"/meshcat/{ROOT}/proposed/trail/001"]["tracks"]}
    vis = [(k["time"], k["value"]) for k in trail[".visible"]["keys"]]
    assert vis[0] == (0.0, False) and vis[1] == (2 * scene.piece_frames, True) and vis[-1][0] == pytest.approx(30.0)


def test_html_size_bound_for_a_30_s_case1_run(system, tmp_path):
    traj = run_scenario(load_scenario("case1"), "proposed", system)
    assert traj.t[-1] == pytest.approx(30.0)
    path = write_animation(traj, tmp_path / "animation.html", k_c=(5, 5, 2.5), title="case1 / proposed")
    size = path.stat().st_size
    assert size <= 5 * MB, f"{size / MB:.2f} MB"
    assert 'src="main.min.js"' not in path.read_text()  # the viewer is inlined
    assert not list(tmp_path.glob(".*"))  # no temporary file left


def test_animation_bad_inputs(short_run, tmp_path):
    out = tmp_path / "a.html"
    with pytest.raises(QuadloadError, match=r"k_c = \[5, 5\] must be 3 finite numbers > 0"):
        write_animation(short_run, out, k_c=[5, 5], title="t")
    with pytest.raises(QuadloadError, match="k_c = .* must be 3 finite numbers > 0"):
        write_animation(short_run, out, k_c=[5, -1, 2], title="t")
    with pytest.raises(QuadloadError, match="fps = 0 is out of range"):
        write_animation(short_run, out, k_c=[5, 5, 5], title="t", fps=0)
    with pytest.raises(QuadloadError, match="must be distinct"):
        write_comparison([("a", short_run), ("a", short_run)], out, k_c=[5, 5, 5], title="t")
    with pytest.raises(QuadloadError, match="run label 'a/b' must be"):
        write_comparison({"a/b": short_run}, out, k_c=[5, 5, 5], title="t")
    with pytest.raises(QuadloadError, match="no trajectory to show"):
        write_comparison({}, out, k_c=[5, 5, 5], title="t")
    assert not out.exists()


def test_comparison_colours_and_legend(short_run, system):
    other = run_scenario(load_scenario("case1", ["duration_s=0.5"]), "pid", system)
    scene = Scene([("proposed", short_run), ("pid", other)], k_c=(5, 5, 2.5))
    cmds = _commands(scene)
    colour = {c["path"]: c["object"]["materials"][0]["color"] for c in cmds if c["type"] == "set_object"}
    for i, label in enumerate(("proposed", "pid")):
        assert colour[f"/meshcat/{ROOT}/{label}/quad/frame_body"] == rgb_hex(PALETTE[i])
        assert colour[f"/meshcat/{ROOT}/{label}/payload/payload_sphere"] == rgb_hex(PALETTE[i])
    assert [e["label"] for e in scene.legend()] == ["proposed", "pid"]
    assert scene.duration() == pytest.approx(1.0)
    # the shorter run's clip is padded to the scene's end (clips stay in step when looping)
    (anim,) = [c for c in cmds if c["type"] == "set_animation"]
    ends = {a["path"]: max(k["time"] for t in a["clip"]["tracks"] for k in t["keys"]) for a in anim["animations"]}
    assert set(np.round(list(ends.values()), 9)) == {30.0}
    moved = load_scenario("case1", ["task.set_point=1,1,1", "duration_s=0.2"])
    with pytest.raises(QuadloadError, match="compare runs of one task"):
        Scene([("proposed", short_run), ("pid", run_scenario(moved, "pid", system))], k_c=(5, 5, 2.5))


def test_animation_written_whole_or_not_at_all(short_run, tmp_path, monkeypatch):
    out = tmp_path / "animation.html"
    out.write_text("previous")
    import pathlib

    real = pathlib.Path.write_text

    def half_then_fail(self, text, *a, **k):
        real(self, text[: len(text) // 2], *a, **k)
        raise OSError("disk full")

    monkeypatch.setattr(pathlib.Path, "write_text", half_then_fail)
    with pytest.raises(OSError, match="disk full"):
        write_animation(short_run, out, k_c=(5, 5, 2.5), title="t")
    monkeypatch.undo()
    assert out.read_text() == "previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["animation.html"]


def test_simulate_html_writes_the_animation(tmp_path):
    out = tmp_path / "run"
    assert main(["simulate", "--case", "swing", "--controller", "hover", "--out", str(out),
                 "--set", "duration_s=0.5", "--html"]) == 0
    page = (out / "animation.html").read_text()
    assert "quadload-config" in page and f"{ROOT}/hover/quad/frame_body" in page
    assert json.loads((out / "metrics.json").read_text())["animation"] == "animation.html"


# --- the live server and player ------------------------------------------------------------------

def _busy_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    return s, s.getsockname()[1]


def test_server_binds_loopback_and_skips_a_busy_port():
    busy, port = _busy_port()
    try:
        with LiveServer.start("<html>quadload page</html>", port=port, tries=5) as server:
            served = int(server.web_url.rsplit(":", 1)[1].split("/")[0])
            assert served != port and port < served < port + 5
            assert server.note and f"port {port}" in server.note
            listening = [c.laddr for c in psutil.Process(server.proc.pid).net_connections("tcp") if c.status == psutil.CONN_LISTEN]
            assert served in [a.port for a in listening]
            assert {a.ip for a in listening} == {"127.0.0.1"}  # web and ZMQ: loopback only
            with urllib.request.urlopen(server.web_url, timeout=5) as resp:
                assert resp.read() == b"<html>quadload page</html>"
            assert server.window.clients() == 0
        assert server.proc.poll() is not None  # the context ends the server
    finally:
        busy.close()


def test_server_with_no_free_port_is_a_clear_error():
    busy, port = _busy_port()
    try:
        with pytest.raises(QuadloadError, match=rf"ports {port}\.\.{port} on 127\.0\.0\.1 are all in use"):
            LiveServer.start("page", port=port, tries=1)
    finally:
        busy.close()


class FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now

    def sleep(self, dt):
        assert dt >= 0
        self.now += dt


def test_player_plays_in_real_time_and_grows_the_trail(short_run):
    scene = Scene([("proposed", short_run)], k_c=(5, 5, 2.5), fps=30)
    rec = CommandRecorder(float_precision="double")
    vis = rec.visualizer()
    scene.draw(vis)
    clock = FakeClock()
    player = Player(scene, vis, speed=2.0, clock=clock, sleep=clock.sleep)
    start = len(rec.commands)
    player.play_once()
    assert clock.now == pytest.approx(0.5)  # 1 s of trajectory at twice real time
    assert player.frames_sent == 31
    cmds = [umsgpack.unpackb(c) for c in rec.commands[start:]]
    quad = [c for c in cmds if c["type"] == "set_transform" and c["path"].endswith("/proposed/quad")]
    assert len(quad) == 31
    np.testing.assert_allclose(np.reshape(quad[-1]["matrix"], (4, 4)).T[:3, 3], short_run.quad_position[-1], atol=1e-12)
    shown = [c for c in cmds if c["type"] == "set_property" and c["property"] == "visible"]
    assert len(shown) == len(scene.trail_pieces(scene.runs[0])) and all(c["value"] for c in shown)
    # a replay hides the trail again
    player.show(0.0)
    hidden = [umsgpack.unpackb(c) for c in rec.commands[-(len(shown) + 4):]]
    assert sum(1 for c in hidden if c["type"] == "set_property" and c["property"] == "visible" and not c["value"]) == len(shown)


def test_live_page_is_the_static_page_without_the_inlined_viewer(short_run):
    scene = Scene([("proposed", short_run)], k_c=(5, 5, 2.5))
    live = render_page("t", {"camera": scene.camera()}, scene.legend(), "note", None)
    assert 'src="main.min.js"' in live and "viewer.connect()" in live and len(live) < 20000
    static = animation_html(scene, "t")
    assert 'src="main.min.js"' not in static and "viewer.connect()" not in static
    assert "var quadloadCommands = [" in static


def test_view_once_is_headless_safe(monkeypatch, capsys):
    """No display, no browser: --once plays a --compare run through and returns; nothing opens a browser."""
    import webbrowser

    def no_browser(*a, **k):
        raise AssertionError("the viewer tried to open a browser")

    for name in ("open", "open_new", "open_new_tab"):
        monkeypatch.setattr(webbrowser, name, no_browser)
    monkeypatch.delenv("DISPLAY", raising=False)
    code = main(["view", "--case", "case1", "--compare", "pid,proposed", "--set", "duration_s=0.4",
                 "--once", "--wait-s", "0", "--port", "0", "--speed", "4"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "simulated case1 / pid" in out and "simulated case1 / proposed" in out
    assert "meshcat viewer: open http://127.0.0.1:" in out and "played once" in out


def _animation_frame_by_frame(scene):
    """The animation as meshcat's own per-frame API builds it (the code before the batched
    tracks): the independent computation the batched one is held to."""
    from meshcat.animation import Animation

    from toolkit.viz.scene import _PathOnly, _unscaled

    anim = Animation(default_framerate=scene.fps)
    root = _PathOnly(("meshcat",))
    end = scene.duration() * scene.fps
    for run in scene.runs:
        base = scene.run_path(run.label)
        keys = [(float(run.time[k] * scene.fps), k) for k in range(run.n)]
        if keys[-1][0] < end - 1e-6:
            keys.append((end, run.n - 1))
        for frame_no, k in keys:
            with anim.at_frame(root, frame_no) as frame:
                frame[f"{base}/quad"].set_transform(run.quad[k])
                frame[f"{base}/payload"].set_transform(run.payload[k])
                cable = frame[f"{base}/cable"]
                cable.set_transform(_unscaled(run.cable[k]))
                cable.set_property("scale", "vector3", [1.0, 1.0, float(np.linalg.norm(run.cable[k][:3, 2]))])
        for j, (_, b) in enumerate(scene.trail_pieces(run)):
            piece = f"{base}/trail/{j:03d}"
            for frame_no, shown in ((0.0, b == 0), (float(run.time[b] * scene.fps), True), (end, True)):
                with anim.at_frame(root, frame_no) as frame:
                    frame[piece].set_property("visible", "boolean", shown)
    return anim


def test_batched_animation_equals_meshcats_frame_by_frame_one(short_run, system):
    """Scene.animation fills the tracks at once (batched quaternions): the lowered animation is
    equal, value for value, to meshcat's per-frame set_transform, for two runs of different
    lengths (one held on its last pose); and the packed bytes are umsgpack's."""
    from meshcat.commands import SetAnimation

    longer = run_scenario(load_scenario("case1", ["duration_s=1.5"]), "lqr", system)
    scene = Scene([("proposed", short_run), ("lqr", longer)], k_c=(5, 5, 2.5))
    fast, slow = scene.animation().lower(), _animation_frame_by_frame(scene).lower()
    assert fast == slow
    keys = [k for clip in fast for t in clip["clip"]["tracks"] for k in t["keys"] if t["type"] == "quaternion"]
    assert len(keys) > 100  # the comparison covered real frames
    for precision in ("single", "double"):  # every command of the page, packed by msgpack and by meshcat's umsgpack
        lowered = []

        class Lowered(CommandRecorder):
            def send(self, command):
                lowered.append(command.lower())
                super().send(command)

        rec = Lowered(float_precision=precision)
        scene.draw(rec.visualizer())
        rec.send(SetAnimation(scene.animation(), play=True, repetitions=1))
        assert len(rec.commands) == len(lowered) > 10
        assert rec.commands == [umsgpack.packb(c, force_float_precision=precision) for c in lowered]


def test_js_quaternions_are_meshcats_at_random_rotations():
    """js_quaternions against meshcat's per-matrix js_quaternion at seeded random rotations and
    the awkward ones (identity, half turns: eigenvalue ties, w = 0)."""
    from meshcat.animation import js_quaternion

    from toolkit.viz.scene import js_quaternions

    rng = np.random.default_rng(3)
    poses = [mtf.random_rotation_matrix(rng.uniform(size=3)) for _ in range(200)]
    poses += [np.eye(4), np.diag([1.0, -1.0, -1.0, 1.0]), np.diag([-1.0, 1.0, -1.0, 1.0]), mtf.rotation_matrix(np.pi, (1, 1, 0))]
    for p in poses:
        p[:3, 3] = rng.normal(size=3)
    got = js_quaternions(np.array(poses))
    for p, q in zip(poses, got):
        assert list(q) == js_quaternion(p)
