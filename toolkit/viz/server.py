"""The meshcat server for ``quadload view``, run as ``python -m toolkit.viz.server`` by :mod:`toolkit.viz.live`.

meshcat's own ZMQ-to-websocket bridge with four changes:

* the web server listens on 127.0.0.1 only (meshcat's listens on every interface), on the first
  free port of ``--port``, ``--port + 1``, ... (``--tries`` of them; ``--port 0``: any free port),
  and the ZMQ socket on a free loopback port;
* ``/static/`` serves quadload's page (read from standard input: legend, title, framed camera)
  instead of meshcat's bare index.html;
* a repeated ``set_property`` replaces the stored one instead of piling up (the live player sets
  the same few properties every frame; a browser that connects late gets the current state);
* a ``clients`` request answers the number of connected browsers, and the server exits when the
  process that started it is gone.

Protocol on standard output: ``zmq_url=...`` and ``web_url=...`` (after ``note=...`` when the first
port was taken), or ``error=...`` and exit status 3 when no port is free.
"""

from __future__ import annotations

import argparse
import errno
import os
import sys

import tornado.httpserver
import tornado.ioloop
import tornado.netutil
import tornado.web
import umsgpack
import zmq
from meshcat.servers.tree import SceneTree, find_node
from meshcat.servers.zmqserver import VIEWER_ROOT, StaticFileHandlerNoCache, WebSocketHandler, ZMQWebSocketBridge

HOST = "127.0.0.1"


class PortsInUse(Exception):
    pass


class PageHandler(tornado.web.RequestHandler):
    def initialize(self, page: str) -> None:
        self.page = page

    def get(self) -> None:
        self.set_header("Content-Type", "text/html; charset=utf-8")
        self.set_header("Cache-Control", "no-store")
        self.write(self.page)


class Bridge(ZMQWebSocketBridge):
    """meshcat's bridge, bound to loopback, with quadload's page (see the module docstring)."""

    def __init__(self, page: str, port: int, tries: int):  # noqa: D107 - replaces the parent's set-up
        self.host = HOST
        self.page = page
        self.websocket_pool = set()
        self.tree = SceneTree()
        self.app = tornado.web.Application([
            (r"/static/", PageHandler, {"page": page}),
            (r"/static/index.html", PageHandler, {"page": page}),
            (r"/static/(.*)", StaticFileHandlerNoCache, {"path": VIEWER_ROOT}),
            (r"/", WebSocketHandler, {"bridge": self}),
        ])
        self.ioloop = tornado.ioloop.IOLoop.current()
        self.fileserver_port, self.taken = self._listen(port, tries)
        self.web_url = f"http://{HOST}:{self.fileserver_port}/static/"
        self.zmq_socket, self.zmq_stream, _ = self.setup_zmq(f"tcp://{HOST}:*")
        self.zmq_url = self.zmq_socket.getsockopt_string(zmq.LAST_ENDPOINT)

    def _listen(self, port: int, tries: int) -> tuple[int, list[int]]:
        candidates = [0] if port == 0 else [p for p in range(port, min(port + tries, 65536))]
        taken = []
        for p in candidates:
            try:
                sockets = tornado.netutil.bind_sockets(p, address=HOST)
            except OSError as exc:
                if exc.errno in (errno.EADDRINUSE, errno.EACCES):
                    taken.append(p)
                    continue
                raise
            server = tornado.httpserver.HTTPServer(self.app)
            server.add_sockets(sockets)
            return sockets[0].getsockname()[1], taken
        raise PortsInUse(f"ports {candidates[0]}..{candidates[-1]} on {HOST} are all in use or not allowed; "
                         "pass --port with a free one (or --port 0 for any free port)")

    def handle_zmq(self, frames):
        cmd = frames[0].decode("utf-8")
        if cmd == "clients":
            self.zmq_socket.send(str(len(self.websocket_pool)).encode("utf-8"))
            return
        if cmd == "set_property" and len(frames) == 3:
            path = [p for p in frames[1].decode("utf-8").split("/") if p]
            data = frames[2]
            key = umsgpack.unpackb(data)["property"]
            node = find_node(self.tree, path)
            node.properties = [p for p in node.properties if umsgpack.unpackb(p)["property"] != key] + [data]
            self.forward_to_websockets(frames)
            self.zmq_socket.send(b"ok")
            return
        super().handle_zmq(frames)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, default=7000)
    parser.add_argument("--tries", type=int, default=20)
    args = parser.parse_args(argv)
    page = sys.stdin.read()
    parent = os.getppid()
    try:
        bridge = Bridge(page, args.port, args.tries)
    except PortsInUse as exc:
        print(f"error={exc}", flush=True)
        return 3
    if bridge.taken:  # before the URLs: the reader stops at web_url
        print(f"note=port {bridge.taken[0]} on {HOST} is in use; serving on port {bridge.fileserver_port}", flush=True)
    print(f"zmq_url={bridge.zmq_url}", flush=True)
    print(f"web_url={bridge.web_url}", flush=True)

    def watch_parent():
        if os.getppid() != parent:  # the viewer is gone (killed): do not linger
            bridge.ioloop.stop()

    tornado.ioloop.PeriodicCallback(watch_parent, 1000).start()
    try:
        bridge.run()
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
