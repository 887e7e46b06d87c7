"""The style pool on hand-made sequences: ordering of the styles, comfort, rules, the conservative cascade."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from d3moe_logs import styles
from d3moe_logs.contract import Style
from d3moe_logs.geometry import global_to_local_se2, yaw_to_quat_wxyz
from d3moe_logs.kinematics import FEATURE_NAMES, features_dict
from d3moe_logs.maps import Lane, MapData, Polygon
from d3moe_logs.records import Agents, EgoState, StylePool, encode
from d3moe_logs.scoring import ScorerMode, causal_forecast, oracle_forecast, score_trajectories
from d3moe_logs.scoring.pdm import ScoringScene, score_scenes
from d3moe_logs.styles import build_style_pool, style_pools_for_sequence

Pose = tuple[float, float, float]


def sequence(
    pose_at: Callable[[float], Pose],
    *,
    n: int = 16,
    speed: float = 10.0,
    lateral_accel: float = 0.0,
    agents_at: Callable[[float, Pose], Agents] | None = None,
) -> tuple[list[EgoState], list[Agents]]:
    """Keyframes at 2 Hz of an ego at constant ``speed`` along ``pose_at(t) -> (x, y, heading)`` (world)."""
    egos, agents = [], []
    for i in range(n):
        t = 0.5 * i
        x, y, h = pose_at(t)
        ts = int(round(t * 1e9))
        qw, qx, qy, qz = (float(v) for v in yaw_to_quat_wxyz(h))
        q = (qw, qx, qy, qz)
        egos.append(
            EgoState(f"tok{i}", ts, (x, y, 0.0), q, h, (speed, 0.0), (0.0, lateral_accel), (0, 1, 0, 0))
        )
        agents.append(Agents.empty(ts) if agents_at is None else agents_at(t, (x, y, h)))
    return egos, agents


def straight(speed: float = 10.0) -> Callable[[float], Pose]:
    return lambda t: (speed * t, 0.0, 0.0)


def arc(speed: float, radius: float) -> Callable[[float], Pose]:
    def pose(t: float) -> Pose:
        th = speed * t / radius
        return (radius * math.sin(th), radius * (1.0 - math.cos(th)), th)

    return pose


def mean_speed(pool: StylePool, style: Style) -> float:
    return pool[style].features["mean_speed_mps"]


def check_pool(pool: StylePool, ego: EgoState, *, map_data: MapData | None = None) -> None:
    """What every pool must satisfy: rules, features, comfort of the kept trajectories (re-scored)."""
    agg, normal, con = pool.trajectories
    assert normal.rule == "logged" and normal.params == {}
    assert agg.rule.startswith("speed_scale") and 1.0 < agg.params["scale"] <= 1.25
    assert con.rule.split("_fallback")[0] in {"gap_keep", "decel_centre", "truncate"}
    for tr in pool.trajectories:
        assert tuple(tr.features) == FEATURE_NAMES
        assert tr.scores["c"] == 1.0, f"{tr.style.label} fails comfort"
    rescored = score_trajectories(pool.poses(), ego, causal_forecast(Agents.empty(0)), map=map_data)
    assert rescored.comfort.tolist() == [1.0, 1.0, 1.0]


def test_straight_road_orders_the_styles_by_speed_and_marks_frames_without_a_future() -> None:
    egos, agents = sequence(straight())
    pools = style_pools_for_sequence(egos, agents)
    assert len(pools) == 16
    assert all(p is not None for p in pools[:8]) and all(p is None for p in pools[8:])
    for ego, pool in zip(egos, pools):
        if pool is None:
            continue
        assert pool.token == ego.token and pool.timestamp_ns == ego.timestamp_ns and pool.scorer == "oracle"
        check_pool(pool, ego)
        assert (
            mean_speed(pool, Style.AGGRESSIVE)
            > mean_speed(pool, Style.NORMAL)
            > mean_speed(pool, Style.CONSERVATIVE)
        )
        np.testing.assert_allclose(pool[Style.NORMAL].poses[:, 0], 10.0 * np.arange(1, 9) * 0.5, atol=1e-9)
        assert pool[Style.CONSERVATIVE].rule == "gap_keep"  # nothing in the way: the first stage is clean


def test_curve_clips_the_aggressive_speed_by_lateral_acceleration() -> None:
    radius, speed = 40.0, 10.0  # 2.5 m/s^2 logged; 1.25 x would be 3.9 m/s^2, above the 3 m/s^2 limit
    egos, agents = sequence(arc(speed, radius), speed=speed, lateral_accel=speed**2 / radius)
    pools = style_pools_for_sequence(egos, agents)
    for ego, pool in zip(egos, pools):
        if pool is None:
            continue
        check_pool(pool, ego)
        assert (
            mean_speed(pool, Style.AGGRESSIVE)
            > mean_speed(pool, Style.NORMAL)
            > mean_speed(pool, Style.CONSERVATIVE)
        )
        assert mean_speed(pool, Style.AGGRESSIVE) <= math.sqrt(3.0 * radius) + 0.3
        # the aggressive path keeps turning with the final curvature past the logged end
        assert (
            pool[Style.AGGRESSIVE].features["net_heading_change_rad"]
            > pool[Style.NORMAL].features["net_heading_change_rad"]
        )


def test_lead_vehicle_keeps_every_style_collision_free() -> None:
    def lead(t: float, ego: Pose) -> Agents:  # a car 25 m ahead at the ego's speed, given in the ego frame
        return Agents(
            int(round(t * 1e9)),
            np.array([[25.0 + 10.0 * t - ego[0], 0.0, 0.0, 4.6, 1.9, 1.6, 0.0]]),
            ("vehicle",),
            np.array([[10.0, 0.0, 0.0]]),
            ("lead",),
        )

    egos, agents = sequence(straight(), agents_at=lead)
    pool = style_pools_for_sequence(egos, agents)[0]
    assert pool is not None
    check_pool(pool, egos[0])
    for tr in pool.trajectories:
        assert tr.scores["nc"] == 1.0 and tr.scores["ttc"] == 1.0, tr.style.label
    assert (
        mean_speed(pool, Style.AGGRESSIVE)
        > mean_speed(pool, Style.NORMAL)
        > mean_speed(pool, Style.CONSERVATIVE)
    )


def _road(*, end_x: float = 400.0, half_width: float = 5.0, lanes: bool = True) -> MapData:
    xs = np.linspace(-100.0, end_x, 26)
    lane = (Lane("ego", np.stack([xs, np.zeros_like(xs)], axis=-1), 3.8),) if lanes else ()
    area = Polygon(
        np.array([[-100.0, -half_width], [end_x, -half_width], [end_x, half_width], [-100.0, half_width]])
    )
    return MapData(drivable=(area,), lanes=lane, name="road")


def test_with_a_map_the_aggressive_path_is_extended_along_the_lane() -> None:
    road = _road()
    egos, agents = sequence(straight())
    pools = style_pools_for_sequence(egos, agents, map=road)
    pool = pools[0]
    assert pool is not None
    check_pool(pool, egos[0], map_data=road)
    assert pool[Style.AGGRESSIVE].params["extended_along_lane"] == 1.0
    assert all(pool[s].scores["dac"] == 1.0 and pool[s].scores["lk"] == 1.0 for s in Style)


def test_conservative_cascade_centres_in_the_lane_when_the_logged_path_leaves_the_road() -> None:
    def drift(t: float) -> Pose:  # 1.2 m to the left over 2 s: the left corners leave a 3.8 m wide road
        u = min(t / 2.0, 1.0)
        return (10.0 * t, 1.2 * (10 * u**3 - 15 * u**4 + 6 * u**5), 0.0)

    road = _road(half_width=1.9)
    egos, agents = sequence(drift)
    pool = style_pools_for_sequence(egos, agents, map=road)[0]
    assert pool is not None
    assert pool[Style.NORMAL].scores["dac"] == 0.0
    con = pool[Style.CONSERVATIVE]
    assert con.rule == "decel_centre" and con.params["centred"] == 1.0
    assert con.scores["dac"] == 1.0 and con.scores["c"] == 1.0


def test_conservative_cascade_truncates_before_the_end_of_the_road() -> None:
    road = _road(end_x=28.0, lanes=False)  # the drivable area ends 28 m ahead; the logged drive runs 40 m
    egos, agents = sequence(straight())
    pool = style_pools_for_sequence(egos, agents, map=road)[0]
    assert pool is not None
    assert pool[Style.NORMAL].scores["dac"] == 0.0
    con = pool[Style.CONSERVATIVE]
    assert con.rule == "truncate" and con.scores["dac"] == 1.0 and con.scores["c"] == 1.0
    assert con.poses[-1, 0] < con.params["stop_distance_m"] + 1e-6


def test_frames_whose_future_has_a_gap_get_no_pool() -> None:
    egos, agents = sequence(straight(), n=14)
    del egos[6], agents[6]  # a missing keyframe: 1 s between frames 5 and 7
    pools = style_pools_for_sequence(egos, agents)
    assert [p is not None for p in pools] == [False] * 13  # every 4 s future crosses the gap or runs out
    egos2, agents2 = sequence(straight(), n=20)
    del egos2[15], agents2[15]
    pools2 = style_pools_for_sequence(egos2, agents2)
    assert [p is not None for p in pools2[:7]] == [True] * 7 and pools2[7] is None


def test_causal_mode_is_recorded_and_inputs_are_checked() -> None:
    egos, agents = sequence(straight(), n=9)
    pools = style_pools_for_sequence(egos, agents, scorer=ScorerMode.CAUSAL)
    assert pools[0] is not None and pools[0].scorer == "causal"
    with pytest.raises(ValueError):
        style_pools_for_sequence(egos, agents[:-1])
    with pytest.raises(ValueError):
        build_style_pool(
            token="x",
            timestamp_ns=0,
            ego=egos[0],
            logged_future=np.zeros((7, 3)),
            forecast=causal_forecast(agents[0]),
            scorer=ScorerMode.CAUSAL,
        )


def _drift(t: float) -> Pose:
    """Along x at 10 m/s, easing 1.2 m to the left over the first 2 s."""
    u = min(t / 2.0, 1.0)
    return (10.0 * t, 1.2 * (10 * u**3 - 15 * u**4 + 6 * u**5), 0.0)


def _traffic(*, lead_x: float, lead_v: float, parked_x: float) -> Callable[[float, Pose], Agents]:
    """A slower lead in the ego's lane and a parked car beside it, given in the ego frame."""

    def at(t: float, ego: Pose) -> Agents:
        return Agents(
            int(round(t * 1e9)),
            np.array(
                [
                    [lead_x + lead_v * t - ego[0], 0.2, 0.0, 4.6, 1.9, 1.6, 0.0],
                    [parked_x - ego[0], 2.5, 0.0, 4.6, 1.9, 1.6, 0.0],
                ]
            ),
            ("vehicle", "vehicle"),
            np.array([[lead_v, 0.0, 0.0], [0.0, 0.0, 0.0]]),
            ("lead", "parked"),
        )

    return at


def test_a_sequence_gives_each_keyframe_the_pool_it_gets_alone(monkeypatch: pytest.MonkeyPatch) -> None:
    """The sequence drives many keyframes' candidates together (in chunks); every pool must be exactly the
    one build_style_pool makes for that keyframe alone."""

    traffic = _traffic(lead_x=30.0, lead_v=6.0, parked_x=70.0)
    drift = _drift
    monkeypatch.setattr(styles, "_RETIME_CHUNK", 3)
    for pose_at, road in ((drift, _road(half_width=1.9)), (straight(), _road(end_x=60.0, lanes=False))):
        egos, agents = sequence(pose_at, n=14, agents_at=traffic)
        pools = style_pools_for_sequence(egos, agents, map=road)
        assert sum(p is not None for p in pools) == 6  # two chunks of 3
        for i, pool in enumerate(pools):
            if pool is None:
                continue
            future = list(zip(egos[i + 1 : i + 9], agents[i + 1 : i + 9]))
            logged = global_to_local_se2(
                egos[i].world_pose_se2, np.stack([e.world_pose_se2 for e, _ in future])
            )
            alone = build_style_pool(
                token=egos[i].token,
                timestamp_ns=egos[i].timestamp_ns,
                ego=egos[i],
                logged_future=logged,
                forecast=oracle_forecast(agents[i], egos[i], future),
                map=road,
            )
            for got, want in zip(pool.trajectories, alone.trajectories):
                assert (got.rule, got.params, got.scores) == (want.rule, want.params, want.scores)
                np.testing.assert_array_equal(got.poses, want.poses)


def _pool_scoring_everything(kf: styles._Keyframe) -> StylePool:
    """The pool as it was made before the lazy cascade: every family driven, every candidate scored at once."""
    poses = styles._pool_poses(kf, styles._retime([(kf.scene, f) for f in kf.families]))
    scene = ScoringScene(poses, kf.ego, kf.forecast, kf.pose, kf.logged, kf.logged_progress_m)
    features = np.stack([[feats[name] for name in FEATURE_NAMES] for feats in map(features_dict, poses)])
    return styles._keep(kf, poses, features, score_scenes([scene], map=kf.map)[0])


def test_the_lazy_cascade_keeps_what_scoring_every_candidate_keeps() -> None:
    """The pool scores the later families (fallbacks, stages 2 and 3) only where the first round leaves the
    choice open; what it keeps, with its scores, must be what scoring all candidates keeps."""

    drift, traffic = _drift, _traffic(lead_x=22.0, lead_v=4.0, parked_x=60.0)
    far_lane = MapData(lanes=(Lane("far", np.array([[-100.0, 300.0], [400.0, 300.0]]), 3.8),), name="far")
    cases = [
        (sequence(straight(), n=10), None),
        (sequence(drift, n=10), _road(half_width=1.9)),  # stage 2: back onto the lane
        (sequence(straight(), n=10), _road(end_x=28.0, lanes=False)),  # stage 3: stop before the end
        (sequence(straight(), n=10, agents_at=traffic), _road()),
        (sequence(drift, n=10, agents_at=traffic), _road(half_width=1.9)),
        (sequence(straight(), n=10, lateral_accel=8.0), _road()),  # nothing comfortable: both fallbacks
        (sequence(straight(), n=10), far_lane),  # no lane near the first round's candidates
    ]
    rules = set()
    for (egos, agents), road in cases:
        for i in range(len(egos) - 8):
            future = list(zip(egos[i + 1 : i + 9], agents[i + 1 : i + 9]))
            logged = global_to_local_se2(
                egos[i].world_pose_se2, np.stack([e.world_pose_se2 for e, _ in future])
            )
            forecast = oracle_forecast(agents[i], egos[i], future)
            ego = egos[i]
            lazy = build_style_pool(
                token=ego.token,
                timestamp_ns=ego.timestamp_ns,
                ego=ego,
                logged_future=logged,
                forecast=forecast,
                map=road,
            )
            kf = styles._Keyframe(
                ego.token,
                ego.timestamp_ns,
                ego,
                logged,
                forecast,
                road,
                ego.world_pose_se2,
                ScorerMode.ORACLE,
            )
            assert encode(lazy) == encode(_pool_scoring_everything(kf))
            rules |= {lazy[Style.AGGRESSIVE].rule, lazy[Style.CONSERVATIVE].rule}
    assert rules >= {
        "speed_scale",
        "speed_scale_fallback",
        "gap_keep",
        "decel_centre",
        "truncate",
        "gap_keep_fallback",
    }


def test_curve_speed_limits_of_many_paths_are_each_paths_own() -> None:
    """The paths' curve limits are swept together, aligned at their ends; each must be, bit for bit, the
    backward recursion run on that path alone (Python floats, as the definition reads)."""
    rng = np.random.default_rng(3)
    paths = []
    for length in (0.4, 1.2, 7.0, 35.0, 120.0):  # a path too short for a curvature (inf), then longer ones
        s = np.linspace(0.0, length, max(2, int(length)))
        heading = np.cumsum(rng.normal(0.0, 0.05, len(s)))
        xy = np.stack([np.cumsum(np.cos(heading)), np.cumsum(np.sin(heading))], axis=-1)
        paths.append(styles._Path(s, xy, heading, float(s[-1]), False))
    room2 = 2.0 * styles.CURVE_BRAKE_MPS2 * styles._CURVE_GRID_M
    for path, got in zip(paths, styles._curve_speed_limits(paths)):
        want = path.lateral_speed_limit().tolist()
        for i in range(len(want) - 2, -1, -1):
            want[i] = min(want[i], math.sqrt(want[i + 1] ** 2 + room2))
        np.testing.assert_array_equal(got, np.array(want))
    assert styles._curve_speed_limits([]) == []


def test_the_pool_layout_names_each_candidates_family() -> None:
    """Row 0 is the logged drive; every other row is a candidate of the family it names, with that family's
    style, stage and fallback; the first round is the logged drive and the first-round families."""
    egos, agents = sequence(straight(), n=10)
    logged = global_to_local_se2(egos[0].world_pose_se2, np.stack([e.world_pose_se2 for e in egos[1:9]]))
    forecast = oracle_forecast(agents[0], egos[0], list(zip(egos[1:9], agents[1:9])))
    kf = styles._Keyframe("t", 0, egos[0], logged, forecast, None, egos[0].world_pose_se2, ScorerMode.ORACLE)
    lay = kf.layout
    assert len(lay.family) == 1 + sum(len(f) for f in kf.families)
    assert (lay.family[0], lay.aggressive[0], lay.conservative[0]) == (-1, False, False)
    first = [0]
    for row in range(1, len(lay.family)):
        fam = kf.families[lay.family[row]]
        assert lay.member[row] == row - 1 - sum(len(f) for f in kf.families[: lay.family[row]])
        assert lay.aggressive[row] == (fam.style is Style.AGGRESSIVE)
        assert lay.conservative[row] == (fam.style is Style.CONSERVATIVE)
        assert (lay.fallback[row], lay.stage[row]) == (fam.fallback, fam.stage)
        if fam.first_round:
            first.append(row)
    assert lay.first_round.tolist() == first
    assert {fam.rule for fam in kf.families} == {
        "speed_scale", "speed_scale_fallback", "gap_keep", "decel_centre", "truncate", "gap_keep_fallback"
    }  # fmt: skip
