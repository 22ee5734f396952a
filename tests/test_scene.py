import dataclasses

import numpy as np
import pytest

from core import AgentKind, SceneError
from tests.conftest import scene


def test_synthetic_scene_validates_and_has_shapes():
    s = scene(0)
    assert s.validate() is s
    a, t = s.agents.num_objects, s.num_frames
    assert s.agents.xy.shape == (a, t, 2) and s.agents.yaw.shape == (a, t)
    assert s.sdv.xy.shape == (1, t, 2) and s.sdv.valid.all()
    assert s.agents.boxes().shape == (a, t, 5)
    assert s.dt == 0.1 and 20.0 <= s.duration_s <= 25.0


def _with(s, name, field, value):
    return dataclasses.replace(s, **{name: dataclasses.replace(getattr(s, name), **{field: value})})


def test_nan_position_is_refused_with_field_name():
    s = scene(1)
    xy = s.agents.xy.copy()
    xy[0, 5, 0] = np.nan
    with pytest.raises(SceneError, match=r"^agents\.xy: non-finite value .* at index \[0, 5, 0\]"):
        _with(s, "agents", "xy", xy).validate()


def test_zero_frames_is_refused():
    s = scene(1)
    sdv = s.sdv
    empty = dataclasses.replace(
        sdv,
        xy=sdv.xy[:, :0],
        yaw=sdv.yaw[:, :0],
        velocity=sdv.velocity[:, :0],
        valid=sdv.valid[:, :0],
    )
    with pytest.raises(SceneError, match="zero frames"):
        s.replace(sdv=empty).validate()


def test_shape_mismatch_names_field():
    s = scene(2)
    with pytest.raises(SceneError, match=r"^agents\.yaw: expected shape"):
        _with(s, "agents", "yaw", s.agents.yaw[:, :-1]).validate()


def test_duplicate_ids_and_bad_kind_are_refused():
    s = scene(2)
    ids = s.agents.ids.copy()
    ids[1] = ids[0]
    with pytest.raises(SceneError, match="not unique"):
        _with(s, "agents", "ids", ids).validate()
    kind = s.agents.kind.copy()
    kind[0] = 99
    with pytest.raises(SceneError, match=r"agents\.kind"):
        _with(s, "agents", "kind", kind).validate()


def test_sdv_must_be_valid_everywhere():
    s = scene(4)
    valid = s.sdv.valid.copy()
    valid[0, 3] = False
    with pytest.raises(SceneError, match=r"^sdv\.valid"):
        _with(s, "sdv", "valid", valid).validate()


def test_agent_kind_counts_are_consistent():
    s = scene(1)  # stop intersection: pedestrians, maybe cyclists
    kinds = set(s.agents.kind.tolist())
    assert kinds <= {int(k) for k in AgentKind}
    assert AgentKind.PEDESTRIAN in kinds


def test_a_one_frame_position_jump_leaves_derived_speeds_smooth():
    import numpy as np

    from core.real.common import MAX_TRACK_ACCEL, RawTrack, to_grid

    t = np.arange(100) * 0.1
    xy = np.stack([8.0 * t, np.zeros(100)], -1)
    xy[40, 0] += 1.0  # the detector put it a metre off for one frame: a 10 m/s spike
    _, _, vel, valid = to_grid(RawTrack(0, t, xy, np.zeros(100), (4.5, 1.9)), t)
    speed = np.linalg.norm(vel, axis=-1)
    assert valid.all()
    assert np.abs(speed - 8.0).max() < 0.5  # differentiated raw it reaches 13 and 3 m/s
    assert np.abs(np.diff(speed) / 0.1).max() <= MAX_TRACK_ACCEL + 1e-9
    # a real stop keeps its shape: 8 m/s to 0 at 4 m/s^2
    v = np.clip(8.0 - 4.0 * np.clip(t - 3.0, 0, None), 0, None)
    x = np.concatenate([[0.0], np.cumsum(v[1:] * 0.1)])
    _, _, vel, _ = to_grid(RawTrack(0, t, np.stack([x, 0 * x], -1), 0 * x, (4.5, 1.9)), t)
    assert np.abs(np.linalg.norm(vel, axis=-1) - v).max() < 0.5
