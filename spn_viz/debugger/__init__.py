"""The viser web debugger: why SafePathNet chose its plan, frame by frame.

Every browser tab is a `Session` with its own state (scene, run, frame, camera, toggles),
its own GUI and its own scene nodes; tabs share only the `Shared` cache of scenes, planners
and runs (a run is computed once, however many tabs ask for it). A session is made of
panels (`panels/`, a file each: `TopPanel`: scene, run, playback; `PlansPanel`,
`InspectPanel`, `AgentsPanel`, `EventsPanel`, `PlotsPanel`, `ExportPanel` in tabs) that
share the session's state and hand it typed values (`ViewOptions`, read once a frame), and
a `Renderer` (`renderer`), which knows no panel: it sends what the pure frame model
(`drawables.frame_drawables`: what one frame draws, where, in which colour, with which
labels) gives it to viser as batched nodes, sending only what changed. One numbering everywhere: the scene's frame.

Scrubbing runs no model (everything per frame comes precomputed from a `Run`); the what-if
gizmo re-predicts one frame. Slider moves are coalesced to the latest by a render thread;
plots, which resend their data, are refreshed only when scrubbing rests.

Modules: `app` (the server, `serve`), `session` (one tab), `shared` (what tabs share),
`state` (a tab's state and view options), `drawables` (the frame model), `renderer`,
`panels/`, `scenes` (the scene list), `moments` and `agent_card` (pure helpers), `common`
and `page` (constants and the page's scripts).
"""

from spn_viz.debugger.app import DebuggerApp, serve
from spn_viz.debugger.common import MAX_SCENES, SCENE_BYTES
from spn_viz.debugger.panels.triage import TriagePanel, triage_events
from spn_viz.debugger.scenes import default_scenes, scene_label, scenes_from
from spn_viz.debugger.session import Session
from spn_viz.debugger.shared import Shared, Start

__all__ = [
    "MAX_SCENES",
    "SCENE_BYTES",
    "DebuggerApp",
    "Session",
    "Shared",
    "Start",
    "TriagePanel",
    "default_scenes",
    "scene_label",
    "scenes_from",
    "serve",
    "triage_events",
]
