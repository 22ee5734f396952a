"""`Planner`: SafePathNet as a planner (`core.planning`'s contract): a trained network, its
feature config and a selection policy."""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
import torch
from scipy.special import softmax

from core.backend import Heads, make_heads
from core.checkpoint import PRETRAINED, PRETRAINED_VERSION, load_model
from core.features import FeatureConfig, Features, collate, featurize, from_frame, map_pieces
from core.model import SafePathNet, decode_plans
from core.planning import AGENT_PREDICTIONS, ATTENTION, NETWORK_INPUT, PlannerBase
from core.policy import Policy, parse_policy
from core.prediction import FramePrediction
from core.scene import Scene


class Planner(PlannerBase):
    """A trained SafePathNet plus its feature config. `plan` is a pure function of its input."""

    capabilities = frozenset({AGENT_PREDICTIONS, ATTENTION, NETWORK_INPUT})

    def __init__(
        self,
        model: SafePathNet,
        meta: dict | None = None,
        features: FeatureConfig | None = None,
        policy: str | Policy = "mincostcc",
        backend: str | Heads | None = "torch",
    ):
        """backend: how the network runs at inference, "torch", "onnx" or "auto" (ONNX
        Runtime when installed and agreeing with torch, see `core.backend`; None the
        default, `$SPN_VIZ_BACKEND` or "auto"), or heads already made for this model
        (shared by planners of one network)."""
        self.model = model.eval()
        self.meta = meta or {}
        self.features = features or FeatureConfig(**self.meta.get("features", {}))
        self.num_plans = int(model.cfg.num_plans)
        self.sdv_history = int(self.features.sdv_history)
        self.name = "SafePathNet"  # `from_checkpoint` adds which one
        self.policy: Policy = parse_policy(policy, self.num_plans)  # parsed once, here
        self._pieces_cache: tuple = ()
        self.heads: Heads = (
            make_heads(model, backend, self.features)
            if backend is None or isinstance(backend, str)
            else backend
        )

    @property
    def backend(self) -> str:
        """What runs the network: "torch" or "onnx"."""
        return "torch" if getattr(self.heads, "__self__", None) is self.model else "onnx"

    @staticmethod
    def from_checkpoint(
        path: str | os.PathLike, policy: str = "mincostcc", backend: str | None = None
    ) -> Planner:
        """backend: None is `core.backend.default_backend()` ("auto" unless set)."""
        model, meta = load_model(path)
        planner = Planner(model, meta, policy=policy, backend=backend)
        shipped = os.path.abspath(path) == os.path.abspath(PRETRAINED)
        planner.name = f"SafePathNet {PRETRAINED_VERSION if shipped else os.path.basename(path)}"
        return planner

    def with_policy(self, policy: str | Policy) -> Planner:
        """The same network, features and backend under another policy (no reload)."""
        other = Planner(self.model, self.meta, self.features, policy=policy, backend=self.heads)
        other.name = self.name
        return other

    def shares_forward(self, other) -> bool:
        return (
            isinstance(other, Planner) and other.model is self.model and other.heads is self.heads
        )

    @staticmethod
    def from_pretrained(policy: str = "mincostcc", backend: str | None = None) -> Planner:
        """The checkpoint shipped with the package (config `small`)."""
        return Planner.from_checkpoint(PRETRAINED, policy=policy, backend=backend)

    def _pieces(self, scene: Scene):
        """The scene's map pieces, cached while the map, route and lights' lanes (which
        light controls which piece) stay the same objects."""
        key = (scene.map, scene.route, scene.lights.lane_ids)
        hit = self._pieces_cache
        if not hit or any(a is not b for a, b in zip(hit[0], key)):
            self._pieces_cache = (key, map_pieces(scene, self.features))
        return self._pieces_cache[1]

    @torch.no_grad()
    def predict(
        self,
        scene: Scene,
        frames: Sequence[int],
        sdv_states: Sequence[np.ndarray] | None = None,
        sdv_speeds: Sequence[np.ndarray] | None = None,
    ) -> list[FramePrediction]:
        """Raw network predictions (no decision) for each frame, batched.

        sdv_states: per frame (5,) world x, y, yaw, v, a replacing the log (closed loop).
        sdv_speeds: per frame (Ks,) m/s past speeds, newest first, replacing the log's.
        """
        pieces = self._pieces(scene)
        feats = [
            featurize(
                scene,
                f,
                self.features,
                pieces,
                None if sdv_states is None else sdv_states[k],
                None if sdv_speeds is None else sdv_speeds[k],
            )
            for k, f in enumerate(frames)
        ]
        return self.predict_features(scene, frames, feats)

    @torch.no_grad()
    def predict_features(
        self, scene: Scene, frames: Sequence[int], feats: Sequence[Features]
    ) -> list[FramePrediction]:
        """`predict` from inputs already made (one `Features` per frame, of `scene`; e.g.
        the input with an element taken out, `core.explain`), in one batch."""
        batch = collate(list(feats))
        out = {k: np.asarray(v) for k, v in self.heads(batch).items()}  # torch's or ORT's
        # the kinematic decoder in float32 as the network's forward has it, in numpy (no
        # gradient here; per-step tensor ops cost more than the arithmetic)
        controls = out["controls"]
        plans = decode_plans(batch["sdv_state"].numpy(), controls, self.model.cfg.max_speed)
        plans = plans.astype(np.float64)  # (B, N, T, 5)
        pp = softmax(out["plan_logits"].astype(np.float64), -1)
        ctrl = controls.astype(np.float64)  # (B, N, T, 2)
        ag = out["agents"].astype(np.float64)  # (B, A, M, T, 3)
        ap = softmax(out["agent_logits"].astype(np.float64), -1)
        preds = []
        for k, f in enumerate(feats):
            pose = f.pose
            a = len(f.agent_index)
            preds.append(
                FramePrediction(
                    frame=int(frames[k]),
                    plans_xy=from_frame(plans[k, ..., :2], pose),
                    plans_yaw=plans[k, ..., 2] + pose[2],
                    plans_speed=plans[k, ..., 3],
                    plans_accel=plans[k, ..., 4],
                    plans_controls=ctrl[k],
                    plan_probs=pp[k],
                    agent_ids=scene.agents.ids[f.agent_index].astype(np.int64),
                    agent_xy=from_frame(ag[k, :a, ..., :2], pose),
                    agent_yaw=ag[k, :a, ..., 2] + pose[2],
                    agent_probs=ap[k, :a],
                )
            )
        return preds
