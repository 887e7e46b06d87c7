"""The lane reference paths of many keyframes at once (``paths.lane_reference_paths_in_ego_frame``): bit for
bit what one keyframe at a time gives, and what the walk did before it was batched (:func:`one_at_a_time`)."""

from __future__ import annotations

import numpy as np
import pytest

from d3moe_logs.geometry import transform_points_2d, wrap_angle
from d3moe_logs.maps import Lane, MapData
from d3moe_logs.scoring import paths
from d3moe_logs.scoring.constants import (
    EGO_REAR_AXLE_TO_CENTER_M,
    LANE_SEARCH_LATERAL_MARGIN_M,
    LANE_SEARCH_MAX_HEADING_RAD,
    PATH_BACK_EXTENSION_M,
    PATH_FORWARD_EXTENSION_M,
    REFERENCE_LANE_LENGTH_M,
)
from d3moe_logs.scoring.paths import Polyline
from d3moe_logs.synth import SynthConfig
from d3moe_logs.synth.world import SynthLog, generate_log

Answer = tuple[Polyline, tuple[str, ...]] | None


def one_at_a_time(map_data: MapData, pose: np.ndarray, ref: np.ndarray | None) -> Answer:
    """The ego-frame lane path and its lane ids as they were found before the batching: one keyframe, lane by
    lane, with Polyline's own projections (``_project_dense`` for the lane search, as it computed)."""
    index = paths.lane_index(map_data)
    x, y, h = (float(v) for v in pose)
    centre = np.array([x + EGO_REAR_AXLE_TO_CENTER_M * np.cos(h), y + EGO_REAR_AXLE_TO_CENTER_M * np.sin(h)])
    best: tuple[float, float, int] | None = None
    for i in index.near((centre[0], centre[1], centre[0], centre[1]), LANE_SEARCH_LATERAL_MARGIN_M).tolist():
        line = index.lines[i]
        if line is None:
            continue
        _, lat, seg = line._project_dense(centre[None])
        key = (abs(float(lat[0])), abs(float(wrap_angle(h - line.segment_headings[seg[0]]))), i)
        if key[0] <= index.lanes[i].width_m / 2.0 + LANE_SEARCH_LATERAL_MARGIN_M and (
            key[1] <= LANE_SEARCH_MAX_HEADING_RAD and (best is None or key < best)
        ):
            best = key
    if best is None:
        return None
    lines = {i: line for i, line in enumerate(index.lines) if line is not None}
    chain = [best[2]]
    ahead = lines[chain[0]].length_m - float(lines[chain[0]].project(centre[None])[0][0])
    left = ref
    while ahead < REFERENCE_LANE_LENGTH_M:
        cur = chain[-1]
        ids = index.lanes[cur].successors
        options = [
            index.by_id[s] for s in ids if index.by_id.get(s, cur) not in chain and index.by_id[s] in lines
        ]
        if not options:
            break
        if left is not None and len(left):
            s_ref, _, _ = lines[cur].project(left)
            left = left[s_ref >= lines[cur].length_m - 1e-6]
        if left is not None and len(left):
            costs = [float(np.mean(np.abs(lines[j].project(left)[1]))) for j in options]
        else:
            end = float(lines[cur].segment_headings[-1])
            costs = [abs(float(wrap_angle(lines[j].segment_headings[0] - end))) for j in options]
        chain.append(options[int(np.argmin(costs))])
        ahead += lines[chain[-1]].length_m
    world = Polyline.from_points(np.concatenate([lines[i].points for i in chain]))
    if world is None:
        return None
    world = world.extended(back_m=PATH_BACK_EXTENSION_M, forward_m=PATH_FORWARD_EXTENSION_M)
    ego = Polyline.from_points(transform_points_2d(pose, world.points))
    assert ego is not None
    return ego, tuple(index.lanes[i].id for i in chain)


def assert_same_line(a: Polyline | None, b: Polyline | None) -> None:
    assert (a is None) == (b is None)
    if a is not None and b is not None:
        assert np.array_equal(a.points, b.points)
        assert np.array_equal(a.cumulative_m, b.cumulative_m)


def check_batch(map_data: MapData, poses: np.ndarray, refs: list[np.ndarray | None]) -> list[Answer]:
    """The batched answers (ego frame, and the world paths' lane ids) equal those of one keyframe at a time
    and :func:`one_at_a_time`'s; returns the batched ones (ego polyline, lane ids)."""
    map_data._cache.clear()
    batch = paths.lane_reference_paths_in_ego_frame(map_data, poses, refs)
    world = paths.lane_reference_paths(map_data, poses, refs)
    # the memo holds every keyframe's answer: asking for one again gives the same object
    for k, (pose, ref) in enumerate(zip(poses, refs)):
        assert paths.lane_reference_path_in_ego_frame(map_data, pose, reference_world_xy=ref) is batch[k]
    map_data._cache.clear()
    single = [
        paths.lane_reference_path_in_ego_frame(map_data, p, reference_world_xy=r) for p, r in zip(poses, refs)
    ]
    single_ids = [paths.lane_reference_path(map_data, p, reference_world_xy=r) for p, r in zip(poses, refs)]
    # the ego lane search hands on the centre's arc length along the lane: Polyline.project's, bit for bit
    index = paths.lane_index(map_data)
    h = poses[:, 2]
    centres = poses[:, :2] + EGO_REAR_AXLE_TO_CENTER_M * np.stack([np.cos(h), np.sin(h)], axis=-1)
    lanes, s0 = paths._ego_lanes(index, centres, h)
    for lane, s, centre in zip(lanes.tolist(), s0.tolist(), centres):
        if lane >= 0:
            line = index.lines[lane]
            assert line is not None and s == float(line.project(centre[None])[0][0])
    out: list[Answer] = []
    for k, (pose, ref) in enumerate(zip(poses, refs)):
        expected = one_at_a_time(map_data, pose, ref)
        assert_same_line(batch[k], single[k])
        assert_same_line(batch[k], None if expected is None else expected[0])
        lane_ids = [None if w is None else w[1] for w in (world[k], single_ids[k], expected)]
        assert lane_ids[0] == lane_ids[1] == lane_ids[2]
        line, w = batch[k], world[k]
        out.append(None if line is None or w is None else (line, w[1]))
    return out


# -- maps ----------------------------------------------------------------------------------------------------
def arc(x0: float, y0: float, radius_m: float, turn_rad: float, n: int = 20) -> np.ndarray:
    """Points of a left turn of ``turn_rad`` on a circle of ``radius_m`` starting at (x0, y0) heading +x."""
    t = np.linspace(0.0, turn_rad, n)
    return np.stack([x0 + radius_m * np.sin(t), y0 + radius_m * (1.0 - np.cos(t))], axis=-1)


def line_xy(x0: float, x1: float, y: float = 0.0, n: int = 12) -> np.ndarray:
    xs = np.linspace(x0, x1, n)
    return np.stack([xs, np.full_like(xs, y)], axis=-1)


def fork_map() -> MapData:
    """``in`` (x -50..0) forks into ``straight`` (on along x), ``left`` (a left curve) and ``gentle`` (a
    slight left), besides a successor not in the map, one without a polyline and ``in`` itself; ``straight``
    forks again into ``ahead`` and ``bend``; ``twin`` lies on ``in`` (a tie: the first lane wins)."""
    gentle = arc(0.0, 0.0, 150.0, 0.6, 30)
    lanes = (
        Lane("in", line_xy(-50.0, 0.0), 3.5, ("straight", "left", "gone", "bare", "gentle", "in")),
        Lane("twin", line_xy(-50.0, 0.0), 3.5, ("straight",)),
        Lane("straight", line_xy(0.0, 60.0), 3.5, ("ahead", "bend")),
        Lane("left", arc(0.0, 0.0, 20.0, np.pi / 2), 3.5, ("up",)),
        Lane("up", np.stack([np.full(5, 20.0), np.linspace(20.0, 300.0, 5)], axis=-1), 3.5),
        Lane("gentle", gentle, 3.5),
        Lane("bare", np.array([[0.0, 0.0]]), 3.5, ("straight",)),
        Lane("ahead", line_xy(60.0, 300.0, n=40), 3.5),
        Lane("bend", bend_xy(), 3.5),
    )
    return MapData(lanes=lanes, name="fork")


def bend_xy() -> np.ndarray:
    """A right curve from (60, 0): the mirror image of a left one."""
    pts = arc(60.0, 0.0, 80.0, 1.2, 40)
    return pts * [1.0, -1.0]


@pytest.fixture(scope="module")
def synthetic_logs() -> list[SynthLog]:
    cfg = SynthConfig(logs=3, frames=40, seed=3, cameras=())
    return [generate_log(cfg, i) for i in range(cfg.logs)]


# -- tests ---------------------------------------------------------------------------------------------------
def test_synthetic_maps_match_one_keyframe_at_a_time(synthetic_logs: list[SynthLog]) -> None:
    """Every keyframe of each log with its logged future (8 poses) as the reference, without one, and
    turned around (no lane), in batches of one log."""
    found = 0
    for log in synthetic_logs:
        pose = log.ego.pose
        poses = pose[:-8]
        refs: list[np.ndarray | None] = [pose[i + 1 : i + 9, :2] for i in range(len(poses))]
        found += sum(a is not None for a in check_batch(log.map, poses, refs))
        check_batch(log.map, poses, [None] * len(poses))
        turned = poses + [0.0, 0.0, np.pi]
        assert all(a is None for a in check_batch(log.map, turned, refs))
    assert found > 50  # most keyframes are on a lane


def test_forks_unknown_and_bare_successors() -> None:
    m = fork_map()
    pose = np.array([-30.0, 0.2, 0.0])
    along_left = arc(0.0, 0.0, 20.0, np.pi / 2)[2:10]
    along_straight = line_xy(5.0, 40.0, n=8)
    along_bend = bend_xy()[3:9]
    cases: list[tuple[np.ndarray, np.ndarray | None]] = [
        (pose, along_left),
        (pose, along_straight),
        (pose, np.concatenate([along_straight, along_bend])),  # passes straight, then picks bend
        (pose, None),  # the straightest: straight, then ahead
        (pose, np.zeros((0, 2))),  # no points: as no reference
        (pose, line_xy(-45.0, -35.0, n=8)),  # every point passed on the first lane
        (pose + [0.0, 0.0, np.pi], None),  # turned around: no lane
        (np.array([-30.0, 30.0, 0.0]), along_left),  # off every lane
        (np.array([-20.0, 0.0, 0.9]), None),  # 52 degrees off: still the lane
        (pose, along_left),  # the same query twice in one batch
    ]
    poses = np.stack([p for p, _ in cases])
    answers = check_batch(m, poses, [r for _, r in cases])
    ids = [None if a is None else a[1] for a in answers]
    assert ids[0] == ("in", "left", "up")
    assert ids[1] == ("in", "straight", "ahead")
    assert ids[2] == ("in", "straight", "bend")
    assert ids[3] == ids[4] == ids[5] == ("in", "straight", "ahead")
    assert ids[6] is None and ids[7] is None
    assert ids[8] == ids[3]
    assert ids[9] == ids[0]


def test_empty_and_single_batches() -> None:
    m = fork_map()
    assert paths.lane_reference_paths_in_ego_frame(m, np.zeros((0, 3)), []) == []
    assert paths.lane_reference_paths(m, np.zeros((0, 3)), []) == []
    check_batch(m, np.array([[-10.0, -0.5, 0.1]]), [None])
    check_batch(MapData(lanes=(Lane("bare", np.zeros((1, 2))),)), np.zeros((2, 3)), [None, np.ones((3, 2))])


def test_projections_too_large_for_the_dense_pass(
    monkeypatch: pytest.MonkeyPatch, synthetic_logs: list[SynthLog]
) -> None:
    """With a tiny dense limit every projection goes through Polyline.project's search, as it did."""
    monkeypatch.setattr(paths, "_DENSE_PROJECT_ELEMENTS", 4)
    m = fork_map()
    pose = np.array([-30.0, 0.2, 0.0])
    refs = [arc(0.0, 0.0, 20.0, np.pi / 2)[2:10], line_xy(5.0, 40.0, n=8), None]
    check_batch(m, np.stack([pose] * 3), refs)
    log = synthetic_logs[0]
    check_batch(
        log.map, log.ego.pose[:-8], [log.ego.pose[i + 1 : i + 9, :2] for i in range(len(log.ego.pose) - 8)]
    )


def test_from_runs_is_from_points_of_each_run() -> None:
    rng = np.random.default_rng(4)
    runs = [rng.normal(size=(n, 2)) * 30 for n in (2, 5, 40, 3)]
    runs.append(np.array([[1.0, 1.0], [1.0, 1.0 + 1e-4]]))  # under 1 mm: None
    regular = [runs, runs[:1], [runs[2]] * 3]
    dup = [runs[1], np.repeat(runs[2], 2, axis=0)]  # consecutive duplicates to drop
    nan = [runs[0], np.concatenate([runs[2], [[np.nan, 0.0]], runs[1]])]
    for pieces in [*regular, dup, nan, [runs[0], np.zeros((1, 2))], [runs[0], np.zeros((0, 2))]]:
        got = Polyline.from_runs(np.concatenate(pieces), np.array([len(p) for p in pieces]))
        assert len(got) == len(pieces)
        for line, piece in zip(got, pieces):
            assert_same_line(line, Polyline.from_points(piece))
    assert Polyline.from_runs(np.zeros((0, 2)), np.zeros(0, dtype=np.int64)) == []


def test_run_helpers_are_numpy_per_run() -> None:
    rng = np.random.default_rng(5)
    counts = rng.integers(1, 20, size=200)
    values = np.abs(rng.normal(size=int(counts.sum()))).round(1)  # ties
    values[rng.integers(0, len(values), size=10)] = np.nan
    starts = np.cumsum(counts) - counts
    first = paths._first_argmin(values, counts)
    assert first.tolist() == [s + int(np.argmin(values[s : s + n])) for s, n in zip(starts, counts)]
    means = paths._run_means(values, counts.tolist())
    expected = [np.mean(values[s : s + n]) for s, n in zip(starts, counts)]
    assert np.array_equal(means, expected, equal_nan=True)
    even = values[:120].copy()  # runs of one length
    even[[6, 9]] = np.nan
    first = paths._first_argmin(even, np.full(30, 4))
    assert first.tolist() == [s + int(np.argmin(even[s : s + 4])) for s in range(0, 120, 4)]
    assert len(paths._first_argmin(np.zeros(0), np.zeros(0, dtype=np.int64))) == 0
