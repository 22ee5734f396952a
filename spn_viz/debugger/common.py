"""What the debugger's modules share: playback speeds, mode labels, the buttons the page's
keys press, what-if targets, the bounds of the shared caches, and text made safe to show."""

from __future__ import annotations

import re

from spn_viz.cache import MB

SPEEDS = {"0.25x": 0.25, "0.5x": 0.5, "1x": 1.0, "2x": 2.0, "4x": 4.0}
MODE_LABELS = {
    "closed loop": "closed_loop",
    "open loop": "open_loop",
    "reactive": "closed_loop_reactive",
}
PLAY_BUTTONS = ("start", "-1", "play/pause", "+1", "end")
FIND_BUTTONS = ("◀ previous", "next ▶")
REST_S = 0.4  # plots refresh once scrubbing rests this long
PLOTLY_CONFIG = {"displayModeBar": False}
MAX_LABELS = 12
OFF, SDV = -2, -1  # what-if targets besides an agent id
# what outlives a tab, each bounded (least recently used goes first): runs (a 24 s scene's
# run is about 20 MB), scenes, the per-frame drawables every tab showing a run shares
# (about 85 KB a frame: 3,000 frames), and planners (one per policy typed)
MAX_RUNS, RUN_BYTES = 32, 768 * MB
MAX_SCENES, SCENE_BYTES = 32, 256 * MB
MAX_DRAWABLES, DRAWABLE_BYTES = 4000, 256 * MB
MAX_PLANNERS = 32


def _plain(text: str, limit: int = 160) -> str:
    """Text from a user's link, safe to show anywhere: letters, digits and a few marks."""
    return re.sub(r"[^\w:.\-/ '=,]", "?", text)[:limit]
