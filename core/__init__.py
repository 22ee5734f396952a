"""spn-viz core: scenes, features, the SafePathNet model, policies, collision, simulator, metrics."""

from core.errors import CheckpointError, SceneError, SpnVizError
from core.scene import AgentKind, LightState, MapData, PolylineKind, Scene, Tracks, TrafficLights
from core.sources import load_scene

__all__ = [
    "Planner",
    "simulate",
    "AgentKind",
    "CheckpointError",
    "LightState",
    "MapData",
    "PolylineKind",
    "Scene",
    "SceneError",
    "SpnVizError",
    "Tracks",
    "TrafficLights",
    "load_scene",
]


def __getattr__(name: str):
    """`core.Planner` and `core.simulate`, imported on first use (they bring in torch)."""
    if name == "Planner":
        from core.planner import Planner

        return Planner
    if name == "simulate":
        from core.sim import simulate

        return simulate
    raise AttributeError(f"module 'core' has no attribute {name!r}")
