"""Metric contract and the Poisson confidence intervals."""

import pytest

from core.evaluation import log_run
from core.metrics import EVENT_METRICS, VALUE_METRICS, evaluate_run, poisson_ci
from core.results import Rate
from tests.conftest import scene


@pytest.mark.parametrize("k, lo, hi", [(0, 0.0, 3.689), (1, 0.0253, 5.572), (10, 4.795, 18.39)])
def test_exact_poisson_ci(k, lo, hi):
    a, b = poisson_ci(k)
    assert a == pytest.approx(lo, abs=2e-3) and b == pytest.approx(hi, abs=2e-3)


def test_rate_scales_to_1k_miles():
    r = Rate.of(3, 2.0)
    assert r.count == 3 and r.per_1k_miles == pytest.approx(1500.0)
    assert r.ci95[0] < 1500.0 < r.ci95[1]


def test_log_replay_has_no_contacts_and_full_progress():
    for seed in range(8):
        m = evaluate_run(log_run(scene(seed)))
        assert not [e for e in m.events if e.kind == "estimated_contacts"], seed
        assert not [e for e in m.events if e.kind in ("passiveness", "aggressiveness")]
        assert m.values["progress"] == pytest.approx(1.0, abs=1e-6)
        assert m.miles > 0


def test_every_metric_has_the_same_contract():
    run = log_run(scene(2))
    for fn in list(EVENT_METRICS.values()) + list(VALUE_METRICS.values()):
        res = fn(run)
        assert isinstance(res.events, tuple) and len(res.events) <= 1
        for e in res.events:
            assert run.frames[0] <= e.start <= e.end <= run.frames[-1]


def _staged(sdv_xy, sdv_v, agent_xy, agent_yaw=0.0):
    """A log run of a synthetic scene restaged: the SDV on `sdv_xy` (F, 2) heading +x at
    `sdv_v` (F,), one agent on `agent_xy` (F, 2), every other agent gone."""
    import dataclasses

    import numpy as np

    run = log_run(scene(0))
    f = len(run.frames)
    sdv = np.zeros((f, 5))
    sdv[:, :2], sdv[:, 3] = sdv_xy, sdv_v
    a = run.agents_xy.shape[0]
    xy = np.zeros((a, f, 2))
    xy[0] = agent_xy
    valid = np.zeros((a, f), bool)
    valid[0] = True
    yaw = np.zeros((a, f))
    yaw[0] = agent_yaw
    return dataclasses.replace(run, sdv=sdv, agents_xy=xy, agents_yaw=yaw, agents_valid=valid)


def _contacts(run):
    return [e for e in evaluate_run(run).events if e.kind == "estimated_contacts"]


def test_contact_from_behind_is_decided_at_first_contact():
    import numpy as np

    from core.metrics import estimated_contacts

    f = len(log_run(scene(0)).frames)
    t = np.arange(f) * 0.1
    stopped = np.zeros((f, 2))
    # a log-replayed agent runs into the stopped SDV from behind and drives on through it:
    # its centre passes the SDV's rear, yet the contact began at the SDV's rear
    behind = np.stack([-20.0 + 5.0 * t, np.zeros(f)], -1)
    assert not estimated_contacts(_staged(stopped, np.zeros(f), behind)).events
    # the SDV drives into a stopped agent ahead: counted
    ahead = np.broadcast_to([15.0, 0.0], (f, 2))
    moving = np.stack([5.0 * t, np.zeros(f)], -1)
    (e,) = _contacts(_staged(moving, np.full(f, 5.0), ahead))
    assert e.agent == int(scene(0).agents.ids[0])
    # a side swipe at the SDV's rear quarter by an agent crossing (not closing along the
    # SDV's heading): counted
    crossing = np.stack([np.full(f, -1.8), -10.0 + 3.0 * t], -1)
    assert _contacts(_staged(stopped, np.zeros(f), crossing, agent_yaw=np.pi / 2))


def test_progress_is_not_capped_at_the_log():
    import dataclasses

    import numpy as np

    run = log_run(scene(0))
    log = run.scene.sdv.xy[0]
    seg = np.linalg.norm(np.diff(log, axis=0), axis=-1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    ahead = (log[-1] - log[-2]) / np.linalg.norm(log[-1] - log[-2])
    s0 = s[run.frames[0]]
    target = s0 + 1.5 * (s[run.frames] - s0)  # 1.5 x the log's distance, past its end
    beyond = np.clip(target - s[-1], 0, None)
    xy = np.stack([np.interp(target, s, log[:, k]) for k in range(2)], -1)
    xy += beyond[:, None] * ahead[None]
    fast = dataclasses.replace(run, sdv=np.concatenate([xy, run.sdv[:, 2:]], -1))
    assert evaluate_run(fast).values["progress"] == pytest.approx(1.5, rel=0.02)


# --- track boundaries: agents appearing, vanishing, one-frame tracks ------------------------


def _boundary_run(sdv_x, sdv_v, agent_x, valid, agent_vx=None):
    """A log run of synth:0 restaged on a straight road along +x: the SDV at `sdv_x` (F,)
    with speed `sdv_v` (F,), one agent on the SDV's line at `agent_x` (F,) observed where
    `valid` (F,) (stored as (0, 0) elsewhere, as scenes store it), its logged velocity
    `agent_vx` (F,) (default: from its positions), every other agent gone."""
    import dataclasses

    import numpy as np

    run = log_run(scene(0))
    f = len(run.frames)
    sdv = np.zeros((f, 5))
    sdv[:, 0], sdv[:, 3] = sdv_x, sdv_v
    sdv[1:, 4] = np.diff(sdv[:, 3]) / run.scene.dt
    a = run.agents_xy.shape[0]
    xy, ok = np.zeros((a, f, 2)), np.zeros((a, f), bool)
    xy[0, :, 0] = np.where(valid, agent_x, 0.0)
    ok[0] = valid
    vx = np.gradient(agent_x, run.scene.dt) if agent_vx is None else agent_vx
    ag = run.scene.agents
    vel = np.zeros_like(ag.velocity)
    vel[0, run.frames, 0] = np.where(valid, vx, 0.0)
    size = ag.size.copy()
    size[0] = [4.5, 1.9]
    sc = run.scene.replace(agents=dataclasses.replace(ag, velocity=vel, size=size))
    return dataclasses.replace(
        run, scene=sc, sdv=sdv, agents_xy=xy, agents_yaw=np.zeros((a, f)), agents_valid=ok
    )


@pytest.mark.parametrize("gap_m", [12.0, 60.0, 178.0])
@pytest.mark.parametrize("edge", ["vanishes", "appears"])
def test_close_calls_ignore_where_a_track_starts_or_ends(gap_m, edge):
    """An agent ahead in the SDV's lane at its speed, near or far, whose track ends (or
    begins) mid-run: no close call at its last (first) observed frame (before: np.gradient
    over the (0, 0) stored where it is not observed gave closing speeds of thousands of m/s,
    a time to collision of 0.01 s)."""
    import numpy as np

    from core.metrics import close_calls

    t = np.arange(len(log_run(scene(0)).frames)) * 0.1
    f = len(t)
    sdv_x, agent_x = 10.0 * t, 10.0 * t + gap_m + 4.5
    valid = np.arange(f) < f // 2 if edge == "vanishes" else np.arange(f) >= f // 2
    run = _boundary_run(sdv_x, np.full(f, 10.0), agent_x, valid)
    assert not close_calls(run).events


def test_a_close_call_at_a_tracks_last_frame_that_is_real_counts():
    """A stopped agent 8 m ahead of the SDV at 10 m/s (time to collision 0.8 s) at the last
    frame it is observed: counted there, with its true time to collision."""
    import numpy as np

    from core.metrics import close_calls

    t = np.arange(len(log_run(scene(0)).frames)) * 0.1
    f = len(t)
    k = f // 2
    sdv_x = np.concatenate([10.0 * t[:k], np.full(f - k, 10.0 * t[k - 1])])
    v = np.concatenate([np.full(k, 10.0), np.zeros(f - k)])
    valid = np.arange(f) == k - 1  # a one-frame track, seen only then
    half = log_run(scene(0)).scene.sdv.size[0, 0] / 2
    stop = sdv_x[k - 1] + half + 4.5 / 2 + 8.0  # 8 m from bumper to bumper at frame k-1
    run = _boundary_run(sdv_x, v, np.full(f, stop), valid, agent_vx=np.zeros(f))
    (e,) = close_calls(run).events
    assert e.start == int(run.frames[k - 1]) and e.value == pytest.approx(0.8, abs=0.01)


def test_contact_from_behind_at_an_agents_first_frame():
    """An agent that appears overlapping the stopped SDV's rear and drives on into it (far
    from the origin, where a difference with (0, 0) points the wrong way): from behind, not
    counted; the SDV driving into an agent that appears ahead of it: counted."""
    import numpy as np

    from core.metrics import estimated_contacts

    t = np.arange(len(log_run(scene(0)).frames)) * 0.1
    f = len(t)
    k = f // 2
    valid = np.arange(f) >= k
    sdv_x = np.full(f, -5000.0)
    half = log_run(scene(0)).scene.sdv.size[0, 0] / 2
    behind = -5000.0 - half - 2.25 + 0.3 + 5.0 * (t - t[k])  # overlaps the SDV's rear at k
    run = _boundary_run(sdv_x, np.zeros(f), behind, valid)
    assert not estimated_contacts(run).events
    ahead = np.full(f, -5000.0)
    moving = -5000.0 - 20.0 + 5.0 * (t - t[k])  # 20 m behind it when it appears
    run = _boundary_run(moving, np.full(f, 5.0), ahead, valid, agent_vx=np.zeros(f))
    (e,) = estimated_contacts(run).events
    assert e.start >= int(run.frames[k])


def test_log_replay_with_tracks_starting_ending_and_of_one_frame_has_no_events():
    """Log replay is every metric's floor: with agents appearing and vanishing near and far
    around the SDV and one-frame tracks, it has no event of any metric (before: close calls
    at the frames where tracks end)."""
    import dataclasses

    import numpy as np

    for seed in (0, 3, 5):
        run = log_run(scene(seed))
        ok = run.agents_valid.copy()
        f = ok.shape[1]
        rng = np.random.default_rng(seed)
        for a in range(ok.shape[0]):
            lo, hi = sorted(rng.integers(0, f, 2))
            ok[a, :lo] = ok[a, hi + 1 :] = False  # appears at lo, vanishes after hi
            if a % 4 == 0:
                ok[a] = False
                ok[a, rng.integers(0, f)] = run.agents_valid[a].any()  # one frame only
        xy = np.where(ok[..., None], run.agents_xy, 0.0)
        cut = dataclasses.replace(run, agents_xy=xy, agents_valid=ok)
        events = evaluate_run(cut).events
        assert not [e for e in events if e.kind == "estimated_contacts"], seed
        for e in (e for e in events if e.kind == "close_calls"):
            assert _really_close(cut, e), (seed, e)  # by the logged velocity, not the cut


def _really_close(run, e) -> bool:
    """Whether close call `e` holds by the agent's logged velocity at the event's frame."""
    import numpy as np

    from core.metrics import HEADWAY_MIN_SPEED, HEADWAY_S, TTC_S

    i = int(np.flatnonzero(run.frames == e.start)[0])
    a = int(np.flatnonzero(run.scene.agents.ids == e.agent)[0])
    h = run.sdv[i, 2]
    d = run.agents_xy[a, i] - run.sdv[i, :2]
    lx = d[0] * np.cos(h) + d[1] * np.sin(h)
    gap = lx - run.scene.sdv.size[0, 0] / 2 - run.scene.agents.size[a, 0] / 2
    vel = run.scene.agents.velocity[a, run.frames[i]]
    closing = run.sdv[i, 3] - (vel[0] * np.cos(h) + vel[1] * np.sin(h))
    ttc = max(gap, 0) / closing if closing > 0 else np.inf
    thw = max(gap, 0) / run.sdv[i, 3] if run.sdv[i, 3] > HEADWAY_MIN_SPEED else np.inf
    return bool(ttc < TTC_S + 1e-6 or thw < HEADWAY_S + 1e-6)


def test_brakes_and_speed_gaps_at_the_end_of_the_sdvs_log():
    """The SDV braking at 5 m/s^2 over the run's last frames: one brake event ending at the
    last frame; at 3 m/s^2 none. Log replay up to the log's last frame: no passiveness or
    aggressiveness there."""
    import numpy as np

    from core.metrics import discomfort_brakes

    run = log_run(scene(0))
    f = len(run.frames)
    t = np.arange(f) * 0.1
    for decel, events in ((5.0, 1), (3.0, 0)):
        v = np.maximum(10.0 - decel * np.clip(t - t[-10], 0, None), 0)
        x = np.cumsum(v) * 0.1
        r = _boundary_run(x, v, np.zeros(f), np.zeros(f, bool))
        got = discomfort_brakes(r).events
        assert len(got) == events
        if events:
            assert got[0].end == int(r.frames[-1])
    assert run.frames[-1] == run.scene.num_frames - 1
    assert not [e for e in evaluate_run(run).events if e.kind in ("passiveness", "aggressiveness")]


def test_track_velocity_against_differences_by_hand():
    """`track_velocity` agrees with differences worked by hand on a track with a gap, a
    first and a last frame and a one-frame stretch."""
    import numpy as np

    from core.kinematics import track_velocity

    x = np.array([0, 1, 3, 6, 0, 0, 20, 0, 30, 32], float)
    ok = np.array([1, 1, 1, 1, 0, 0, 1, 0, 1, 1], bool)
    xy = np.stack([x, np.zeros_like(x)], -1)
    fb = np.stack([np.full(10, 9.0), np.zeros(10)], -1)
    v = track_velocity(xy, ok, 0.5, fb)[:, 0]
    want = [2.0, 3.0, 5.0, 6.0, 0.0, 0.0, 9.0, 0.0, 4.0, 4.0]
    assert v.tolist() == pytest.approx(want)


def _through_a_light(state):
    """A signalised intersection's log run whose SDV crosses a stop line, with every light
    set to `state` at every frame, and the shapely oracle of that crossing: the first frame
    whose front-bumper step intersects a bar across a stop line (the lane's end, 2.5 m each
    side) whose lane runs within 45 degrees of the SDV's heading."""
    import dataclasses

    import numpy as np
    from shapely.geometry import LineString

    for seed in range(300_000, 300_100):
        sc = scene(seed, "signalised_intersection")
        run = log_run(sc)
        h = run.sdv[:, 2]
        front = run.sdv[:, :2] + sc.sdv.size[0, 0] / 2 * np.stack([np.cos(h), np.sin(h)], -1)
        bars = []
        for lane in sc.lights.lane_ids:
            for e in np.flatnonzero(sc.map.lane_id == lane):
                p = sc.map.polyline(int(e))
                u = (p[-1] - p[-2]) / np.linalg.norm(p[-1] - p[-2])
                n = np.array([-u[1], u[0]]) * 2.5
                bars.append((LineString([p[-1] - n, p[-1] + n]), u))
        first = None
        for i in range(1, len(front)):
            step = LineString([front[i - 1], front[i]])
            along = [u for bar, u in bars if step.intersects(bar)]
            if any(u @ [np.cos(h[i]), np.sin(h[i])] > np.cos(np.pi / 4) for u in along):
                first = int(run.frames[i])
                break
        if first is not None:
            lights = dataclasses.replace(sc.lights, state=np.full_like(sc.lights.state, state))
            return log_run(sc.replace(lights=lights)), first
    raise AssertionError("no signalised intersection whose log crosses a stop line")


def test_a_red_light_run_is_the_frame_the_front_crosses_the_line_on_red():
    from core.metrics import red_light_violations
    from core.scene import LightState

    run, first = _through_a_light(LightState.RED)
    (e,) = red_light_violations(run).events
    assert (e.kind, e.start, e.end, e.agent, e.severity) == (
        "red_light_violations", first, first, -1, "error",
    )  # fmt: skip
    i = int((run.frames == first).nonzero()[0][0])
    assert e.value == run.sdv[i, 3] > 1.0  # the speed across the line
    assert [x for x in evaluate_run(run).events if x.kind == "red_light_violations"] == [e]
    for state in (LightState.GREEN, LightState.YELLOW, LightState.UNKNOWN):
        assert not red_light_violations(_through_a_light(state)[0]).events, state


def test_no_red_light_run_short_of_the_line_across_it_sideways_or_on_log_replay():
    import dataclasses

    import numpy as np

    from core.metrics import red_light_violations
    from core.scene import LightState

    run, first = _through_a_light(LightState.RED)
    i = int((run.frames == first).nonzero()[0][0])
    # the SDV stopping short of the line: held from the frame before its front crosses
    sdv = run.sdv.copy()
    sdv[i:, :3] = sdv[i - 1, :3]
    sdv[i:, 3:] = 0.0
    assert not red_light_violations(dataclasses.replace(run, sdv=sdv)).events
    # the same path driven with the SDV turned 60 degrees off the lane's heading
    sdv = run.sdv.copy()
    sdv[:, 2] += np.pi / 3
    sdv[:, :2] = run.sdv[:, :2] - run.scene.sdv.size[0, 0] / 2 * (
        np.stack([np.cos(sdv[:, 2]), np.sin(sdv[:, 2])], -1)
        - np.stack([np.cos(run.sdv[:, 2]), np.sin(run.sdv[:, 2])], -1)
    )  # the front on the log's front path
    assert not red_light_violations(dataclasses.replace(run, sdv=sdv)).events
    # log replay stops for red (and for yellow where it can): none on 20 intersections
    for seed in range(300_000, 300_020):
        sc = scene(seed, "signalised_intersection")
        assert sc.lights.state.size and (sc.lights.state == LightState.RED).any()
        assert not red_light_violations(log_run(sc)).events, seed
