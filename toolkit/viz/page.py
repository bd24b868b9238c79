"""The viewer page: meshcat's viewer plus a title, a legend, a time readout and a framed camera.

One template serves both uses: the static animation (meshcat's JavaScript and every scene command
inlined, no server, no network) and the live server's page (script loaded from the server, the
scene streamed over its websocket). ``window.quadload`` holds the page's configuration, and
``document.body.dataset.quadloadReady`` turns "yes" once the scene commands are applied (static)
or the camera is framed (live); the browser tests read both.
"""

from __future__ import annotations

import base64
import html
import json
from collections.abc import Mapping, Sequence
from pathlib import Path

from meshcat.servers.zmqserver import VIEWER_ROOT

MESHCAT_JS = Path(VIEWER_ROOT) / "main.min.js"

_STYLE = """
body { margin: 0; font-family: sans-serif; }
#meshcat-pane { width: 100vw; height: 100vh; overflow: hidden; }
#quadload-overlay { position: absolute; left: 8px; top: 8px; padding: 6px 10px; max-width: 40vw;
  background: rgba(255, 255, 255, 0.82); border-radius: 4px; font-size: 13px; color: #111; }
#quadload-overlay .title { font-weight: bold; margin-bottom: 3px; }
#quadload-overlay .row { white-space: nowrap; }
#quadload-overlay .swatch { display: inline-block; width: 12px; height: 12px; margin-right: 5px;
  vertical-align: -1px; border: 1px solid #333; }
#quadload-overlay .note { color: #444; font-size: 11px; margin-top: 3px; }
"""

# Runs after the viewer exists: frame the camera, keep the time readout current.
_SCRIPT = """
var quadload = JSON.parse(document.getElementById("quadload-config").textContent);
function quadloadThree(p) { return [p[0], p[2], -p[1]]; }  // meshcat world (z up) -> three.js (y up)
function quadloadFrameCamera() {
  var e = quadloadThree(quadload.camera.eye), t = quadloadThree(quadload.camera.target);
  viewer.camera.position.set(e[0], e[1], e[2]);
  viewer.controls.target.set(t[0], t[1], t[2]);
  viewer.controls.update();
  viewer.set_dirty();
}
function quadloadTime() {
  // static: the animation clock; live: the time the player last sent
  if (quadload.live) {
    var node = viewer.scene_tree.children["meshcat"];
    node = node && node.children[quadload.root];
    return node && node.object.quadload_time !== undefined ? node.object.quadload_time : 0;
  }
  return viewer.animator.time || 0;
}
function quadloadTick() {
  var el = document.getElementById("quadload-time");
  el.textContent = "t = " + quadloadTime().toFixed(2) + " s of " + quadload.duration.toFixed(2) + " s";
  requestAnimationFrame(quadloadTick);
}
"""


def _legend_html(title: str, legend: Sequence[Mapping[str, str]], note: str) -> str:
    rows = "".join(
        f'<div class="row" data-label="{html.escape(e["label"])}" data-colour="{html.escape(e["colour"])}">'
        f'<span class="swatch" style="background:{html.escape(e["colour"])}"></span>'
        f'{html.escape(e["label"])} <span class="status">({html.escape(e["status"])})</span></div>'
        for e in legend
    )
    return (f'<div id="quadload-overlay"><div class="title">{html.escape(title)}</div>'
            f'<div id="quadload-legend">{rows}</div><div id="quadload-time"></div>'
            f'<div class="note">{html.escape(note)}</div></div>')


def _config_json(config: Mapping) -> str:
    # inside <script>: no "</script>" or "<!--" can appear
    return json.dumps(config, separators=(",", ":")).replace("<", "\\u003c").replace(">", "\\u003e")


def render_page(title: str, config: Mapping, legend: Sequence[Mapping[str, str]], note: str,
                commands: Sequence[bytes] | None) -> str:
    """The HTML page. ``commands`` (msgpack-packed meshcat commands) makes a static page with the
    viewer script inlined; ``None`` makes the live page (script from /static/, websocket)."""
    if commands is None:
        viewer_script = '<script type="text/javascript" src="main.min.js"></script>'
        start = ('try { viewer.connect(); } catch (e) { console.info("no meshcat server: ", e); }\n'
                 'quadloadFrameCamera();\ndocument.body.dataset.quadloadReady = "yes";\n')
    else:
        js = MESHCAT_JS.read_text(encoding="utf-8")
        if "</script" in js.lower():
            raise RuntimeError(f"{MESHCAT_JS} contains '</script' and cannot be inlined")
        viewer_script = f'<script type="text/javascript">{js}</script>'
        blobs = ",\n".join(f'"{base64.b64encode(c).decode("ascii")}"' for c in commands)
        start = (f"var quadloadCommands = [{blobs}];\n"
                 "quadloadCommands.forEach(function (b64) {\n"
                 "  var s = atob(b64), bytes = new Uint8Array(s.length);\n"
                 "  for (var i = 0; i < s.length; i++) bytes[i] = s.charCodeAt(i);\n"
                 "  viewer.handle_command_bytearray(bytes);\n"
                 "});\n"
                 "quadloadFrameCamera();\ndocument.body.dataset.quadloadReady = \"yes\";\n")
    return f"""<!DOCTYPE html>
<html>
<head><meta charset="utf-8"><title>{html.escape(title)}</title><style>{_STYLE}</style></head>
<body>
<div id="meshcat-pane"></div>
{_legend_html(title, legend, note)}
<script type="application/json" id="quadload-config">{_config_json(config)}</script>
{viewer_script}
<script type="text/javascript">
var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
{_SCRIPT}
{start}quadloadTick();
</script>
</body>
</html>
"""
