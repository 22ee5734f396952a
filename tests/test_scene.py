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
