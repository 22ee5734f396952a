"""The server and its sessions, one per connected tab, and `serve`."""

from __future__ import annotations

import contextlib
import io
import threading
import time
from pathlib import Path

import viser

from core.results import Located
from spn_viz.cache import BoundedCache, few_heaps, release_memory
from spn_viz.debugger.common import MAX_PLANNERS
from spn_viz.debugger.scenes import scene_label
from spn_viz.debugger.session import Session
from spn_viz.debugger.shared import Shared, Start


class DebuggerApp:
    """The server and its sessions, one per connected tab (`sessions[client_id]`). A tab
    that closes takes its session with it: the session is dropped here, its threads end, and
    once tabs stop closing for `RELEASE_S` the memory they freed is handed back."""

    RELEASE_S = 1.0

    def __init__(self, server: viser.ViserServer, shared: Shared):
        self.server, self.shared = server, shared
        self.sessions: dict[int, Session] = {}
        self.connected = threading.Condition()
        self._release: threading.Timer | None = None
        server.on_client_connect(self._connect)
        server.on_client_disconnect(self._disconnect)

    def _connect(self, client: viser.ClientHandle) -> None:
        s = Session(client, self.shared)
        with self.connected:
            self.sessions[client.client_id] = s
            self.connected.notify_all()
        s.load_scene(next(iter(self.shared.scenes)))

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self.connected:
            s = self.sessions.pop(client.client_id, None)
        if s is None:
            return
        s.close()
        with self.connected:  # one release after a burst of closing tabs
            if self._release is not None:
                self._release.cancel()
            self._release = threading.Timer(self.RELEASE_S, release_memory)
            self._release.daemon = True
            self._release.start()

    def wait_for_sessions(self, n: int, timeout: float = 30.0) -> list[Session]:
        t0 = time.time()
        with self.connected:
            while len(self.sessions) < n and time.time() - t0 < timeout:
                self.connected.wait(timeout=0.2)
        return list(self.sessions.values())


def serve(
    scenes: dict[str, str],
    checkpoint: str | None,
    host: str = "127.0.0.1",
    port: int = 8080,
    block: bool = True,
    out_dir: Path = Path("recordings"),
    start: Start | None = None,
    triage: list[Located] | None = None,
    ghosts: dict[str, str | None] | None = None,
) -> DebuggerApp:
    """Start the debugger on host:port (viser moves to the next free port); each tab that
    connects gets its own session on the first scene (at `start`'s frame and policy); with
    `triage` (`triage_events` of an evaluation) a Triage tab walks through its events;
    `ghosts` ({label: checkpoint path, None the shipped one}) are other checkpoints the
    Compare ghost can drive."""
    from core.planning import MultiPlanPlanner as Planner
    from core.plugins import load_planner

    few_heaps()  # before the server's threads allocate (spn_viz.cache)

    def load(source: str | None) -> Planner:  # a checkpoint or another planner
        return load_planner(source, "mincost")

    bases = {None: load(checkpoint)}
    for label, ck in (ghosts or {}).items():
        bases[label] = load(ck)
    # a planner per policy typed shares its checkpoint's network: small, but bounded too
    planners: BoundedCache[Planner] = BoundedCache(MAX_PLANNERS, 1, size=lambda _: 0)

    def planner_for(policy: str, label: str | None = None) -> Planner:
        hit = planners.get((label, policy))
        if hit is None:
            hit = planners.put((label, policy), bases[label].with_policy(policy))
        return hit

    if triage is not None:  # every scene an event names can be opened
        scenes = dict(scenes)
        for e in triage:
            if e.uri not in scenes.values():
                label = scene_label(e.uri)
                scenes[label if label not in scenes else e.uri] = e.uri
    start = start or Start()
    shared = Shared(
        scenes, planner_for, checkpoint or "pretrained", out_dir, start, triage, tuple(ghosts or {})
    )
    # viser prints its own banner with the URL whatever `verbose` says; ours is the one line
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host=host, port=port, label="spn-viz", verbose=False)
    app = DebuggerApp(server, shared)
    print(f"spn-viz debugger: http://{host}:{server.get_port()}", flush=True)
    if block:
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            server.stop()
    return app
