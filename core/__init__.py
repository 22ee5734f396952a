"""spn-viz core: scenes, features, the SafePathNet model, policies, collision, simulator, metrics."""

from core.errors import CheckpointError, SceneError, SpnVizError
from core.scene import AgentKind, LightState, MapData, PolylineKind, Scene, Tracks, TrafficLights
from core.sources import load_scene

__all__ = [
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
