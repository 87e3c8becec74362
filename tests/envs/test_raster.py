"""Tests of the BEV rasteriser (``d2p_rl.envs.raster``) on small constructed scenes.

Pixel expectations are worked out by hand from ``spaces.EGO_GRID`` (36 m ahead, 12 m behind, +-24 m
sideways, 0.75 m/px): frame point (x, y) lies in row ``(36 - x) / 0.75 - 0.5`` and column
``(24 - y) / 0.75 - 0.5``.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
try:
    from d2p_rl.envs import raster
except ImportError:  # package not installed: load the module from the source tree
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    _spec = importlib.util.spec_from_file_location("d2p_rl_envs_raster", ROOT / "envs" / "raster.py")
    raster = importlib.util.module_from_spec(_spec)
    sys.modules[_spec.name] = raster
    _spec.loader.exec_module(raster)

from d2p_rl import spaces  # noqa: E402  (importable once ROOT is on sys.path)
from d2p_rl.geometry import RasterGrid, frame_to_world  # noqa: E402

EGO = {name: i for i, name in enumerate(spaces.EGO_CHANNELS)}
RSU = {name: i for i, name in enumerate(spaces.RSU_CHANNELS)}
H, W = spaces.EGO_GRID.shape


def square(cx: float, cy: float, half: float) -> np.ndarray:
    """Axis-aligned square building centred at (cx, cy)."""
    return np.array([[cx - half, cy - half], [cx + half, cy - half], [cx + half, cy + half], [cx - half, cy + half]])


def objects(rows: list[dict]) -> raster.Objects:
    """Objects from dicts with keys xy, heading, length, width, velocity, vru (occludes = not vru)."""
    return raster.Objects(
        xy=np.array([r["xy"] for r in rows], dtype=float).reshape(-1, 2),
        heading=np.array([r.get("heading", 0.0) for r in rows]),
        length=np.array([r.get("length", 4.0) for r in rows]),
        width=np.array([r.get("width", 2.0) for r in rows]),
        velocity=np.array([r.get("velocity", (0.0, 0.0)) for r in rows], dtype=float).reshape(-1, 2),
        is_vru=np.array([r.get("vru", False) for r in rows], dtype=bool),
        occludes=np.array([not r.get("vru", False) for r in rows], dtype=bool),
    )


def cyclist(xy, **kw) -> dict:
    return {"xy": xy, "length": 1.8, "width": 0.8, "vru": True, **kw}


def pixel_of(grid: RasterGrid, pose, world_xy) -> tuple[int, int]:
    """Pixel (row, col) containing a world point in the view of ``pose``."""
    from d2p_rl.geometry import world_to_frame

    rc = grid.to_pixel(world_to_frame(np.asarray(world_xy, dtype=float), pose))
    return int(round(rc[0])), int(round(rc[1]))


@pytest.fixture(scope="module")
def empty_map() -> raster.StaticMap:
    return raster.StaticMap(lanes=[], lane_widths=[], lane_lines=[], buildings=[])


@pytest.fixture(scope="module")
def intersection_map() -> raster.StaticMap:
    gymnasium = pytest.importorskip("gymnasium")
    pytest.importorskip("highway_env")
    env = gymnasium.make("intersection-v1").unwrapped
    env.reset(seed=0)
    return raster.StaticMap.from_road(env.road.network, buildings=[])


# ---------------------------------------------------------------------------------------------------------


def test_view_shapes_and_binary_layers():
    ras = raster.Rasterizer(raster.StaticMap([], [], [], [square(15.0, 15.0, 5.0)]))
    objs = objects([{"xy": (10.0, 0.0)}, cyclist((5.0, 5.0))])
    ego = ras.ego_view((0.0, 0.0, 0.0), objs, None, np.array([[0.0, 0.0], [30.0, 0.0]]))
    rsu = ras.rsu_view((0.0, 0.0, 0.0), objs)
    assert ego.shape == (len(spaces.EGO_CHANNELS), *spaces.EGO_GRID.shape) and ego.dtype == np.uint8
    assert rsu.shape == (len(spaces.RSU_CHANNELS), *spaces.RSU_GRID.shape) and rsu.dtype == np.uint8
    for name in ("drivable", "lane_lines", "route", "vehicles", "vrus", "visibility"):
        assert set(np.unique(ego[EGO[name]])) <= {0, 255}, name
    assert ego[EGO["vehicles"]].any() and ego[EGO["vrus"]].any() and ego[EGO["route"]].any()
    assert rsu[RSU["vehicles"]].any() and rsu[RSU["vrus"]].any()
    empty = ras.ego_view((0.0, 0.0, 0.0), raster.Objects.empty())
    assert not empty[EGO["vehicles"]].any() and (empty[EGO["vx"]] == raster.VELOCITY_ZERO).all()


def test_object_ahead_lands_on_hand_computed_pixels(empty_map):
    ras = raster.Rasterizer(empty_map)
    # Ego heading east (world +x); a 4 m x 2 m car 10 m ahead covers frame x in [8, 12], y in [-1, 1]:
    # rows with 36 - (r + 0.5) 0.75 in [8, 12] -> 32..36, columns with 24 - (c + 0.5) 0.75 in [-1, 1] -> 31, 32.
    view = ras.ego_view((0.0, 0.0, 0.0), objects([{"xy": (10.0, 0.0)}]))
    rows, cols = np.nonzero(view[EGO["vehicles"]])
    assert set(rows) == set(range(32, 37)) and set(cols) == {31, 32}
    assert abs(rows.mean() - ((36 - 10) / 0.75 - 0.5)) < 0.5
    # The same relative scene at another heading gives the same pixels (the view rotates with the ego).
    h = 2.0
    pose = (3.0, -4.0, h)
    ahead = np.array(pose[:2]) + 10.0 * np.array([math.cos(h), math.sin(h)])
    rotated = ras.ego_view(pose, objects([{"xy": ahead, "heading": h}]))
    np.testing.assert_array_equal(rotated[EGO["vehicles"]], view[EGO["vehicles"]])


def test_visual_left_is_low_columns(empty_map):
    ras = raster.Rasterizer(empty_map)
    h = 0.7
    left = 10.0 * np.array([math.sin(h), -math.cos(h)])  # what a viewer sees as the ego's left
    view = ras.ego_view((0.0, 0.0, h), objects([{"xy": left, "heading": h}]))
    rows, cols = np.nonzero(view[EGO["vehicles"]])
    assert len(cols) and cols.max() < W // 2
    assert abs(cols.mean() - ((24 - 10) / 0.75 - 0.5)) < 0.5  # frame y = +10 m
    assert abs(rows.mean() - (36 / 0.75 - 0.5)) < 0.5  # frame x = 0


def test_self_is_neither_drawn_nor_occluding(empty_map):
    ras = raster.Rasterizer(empty_map)
    scene = objects([{"xy": (0.0, 0.0)}, {"xy": (15.0, 0.0)}])
    view = ras.ego_view((0.0, 0.0, 0.0), scene, self_index=0)
    r, c = pixel_of(spaces.EGO_GRID, (0.0, 0.0, 0.0), (0.0, 0.0))
    assert view[EGO["vehicles"], r, c] == 0
    r, c = pixel_of(spaces.EGO_GRID, (0.0, 0.0, 0.0), (15.0, 0.0))
    assert view[EGO["vehicles"], r, c] == 255
    # The ego's own box blocks nothing: everything but the shadow of the car ahead is visible.
    shadow = ras.visibility((0.0, 0.0, 0.0), spaces.EGO_GRID, objects([{"xy": (15.0, 0.0)}]))
    np.testing.assert_array_equal(view[EGO["visibility"]] > 0, shadow)
    assert shadow.mean() > 0.9


def test_building_hides_cyclist_from_ego_but_not_from_rsu():
    pose = (0.0, 0.0, 0.0)
    building = square(10.0, 0.0, 2.0)  # 4 m x 4 m, 8..12 m straight ahead
    bike = objects([cyclist((20.0, 0.0))])
    ras = raster.Rasterizer(raster.StaticMap([], [], [], [building]))
    ego = ras.ego_view(pose, bike)
    r, c = pixel_of(spaces.EGO_GRID, pose, (20.0, 0.0))
    assert not ego[EGO["vrus"]].any()
    assert ego[EGO["visibility"], r, c] == 0
    # Inside the building is never visible; beside it the view is clear.
    rb, cb = pixel_of(spaces.EGO_GRID, pose, (10.0, 0.0))
    assert ego[EGO["visibility"], rb, cb] == 0
    rs, cs = pixel_of(spaces.EGO_GRID, pose, (20.0, 10.0))
    assert ego[EGO["visibility"], rs, cs] == 255
    # Without the building the ego sees the cyclist.
    open_view = raster.Rasterizer(raster.StaticMap([], [], [], [])).ego_view(pose, bike)
    assert open_view[EGO["vrus"], r, c] == 255
    # An RSU north of the cyclist (world -y; the building is west of the cyclist) sees it.
    rsu_pose = (20.0, -20.0, math.pi / 2)
    rsu = ras.rsu_view(rsu_pose, bike)
    rr, cr = pixel_of(spaces.RSU_GRID, rsu_pose, (20.0, 0.0))
    assert rsu[RSU["vrus"], rr, cr] == 255
    assert rsu[RSU["visibility"], rr, cr] == 255
    # ... and the RSU's own line of sight is still cut by the building: behind it (from the RSU) is dark.
    rsu_west = ras.rsu_view((30.0, 0.0, math.pi), bike)
    rw, cw = pixel_of(spaces.RSU_GRID, (30.0, 0.0, math.pi), (2.0, 0.0))
    assert rsu_west[RSU["visibility"], rw, cw] == 0


def test_truck_hides_car_behind_it(empty_map):
    ras = raster.Rasterizer(empty_map)
    pose = (0.0, 0.0, 0.0)
    ego = {"xy": (0.0, 0.0)}
    truck = {"xy": (10.0, 0.0), "length": 10.0, "width": 3.0}
    car = {"xy": (28.0, 0.0), "velocity": (5.0, 0.0)}
    r, c = pixel_of(spaces.EGO_GRID, pose, (28.0, 0.0))
    hidden = ras.ego_view(pose, objects([ego, truck, car]), self_index=0)
    assert hidden[EGO["vehicles"], r, c] == 0 and hidden[EGO["visibility"], r, c] == 0
    assert hidden[EGO["vx"], r, c] == raster.VELOCITY_ZERO
    # The truck itself is drawn over its whole footprint (its seen side does not hide the rest of it).
    # Frame x in [5, 15] -> rows 28..40; |y| <= 1.5 -> columns 30..33.
    rows, cols = np.nonzero(hidden[EGO["vehicles"]])
    assert set(rows) == set(range(28, 41)) and set(cols) == {30, 31, 32, 33} and len(rows) == 13 * 4
    shown = ras.ego_view(pose, objects([ego, car]), self_index=0)
    assert shown[EGO["vehicles"], r, c] == 255 and shown[EGO["visibility"], r, c] == 255
    # A VRU does not block the ego's view; nor does the truck block the RSU's.
    behind_bike = ras.ego_view(pose, objects([ego, cyclist((10.0, 0.0)), car]), self_index=0)
    assert behind_bike[EGO["vehicles"], r, c] == 255
    rsu = ras.rsu_view(pose, objects([truck, car]))
    rr, cr = pixel_of(spaces.RSU_GRID, pose, (28.0, 0.0))
    assert rsu[RSU["vehicles"], rr, cr] == 255


def test_overlapping_occluders_and_partial_occlusion(empty_map):
    ras = raster.Rasterizer(empty_map)
    pose = (0.0, 0.0, 0.0)
    # A car overlapping the sensor (a collision) does not black out the view.
    crash = ras.visibility(pose, spaces.EGO_GRID, objects([{"xy": (1.0, 0.5)}]))
    assert crash.mean() > 0.99
    # A wall of two trucks side by side: both are drawn, the area behind both is dark.
    wall = [{"xy": (10.0, y), "length": 10.0, "width": 3.0} for y in (1.4, -1.4)]
    view = ras.ego_view(pose, objects(wall))
    for y in (1.4, -1.4):
        r, c = pixel_of(spaces.EGO_GRID, pose, (10.0, y))
        assert view[EGO["vehicles"], r, c] == 255
    r, c = pixel_of(spaces.EGO_GRID, pose, (25.0, 0.0))
    assert view[EGO["visibility"], r, c] == 0


def test_velocity_encoding_round_trip_in_frame_axes(empty_map):
    step = spaces.VELOCITY_SCALE / 127.0
    v = np.linspace(-spaces.VELOCITY_SCALE, spaces.VELOCITY_SCALE, 1001)
    np.testing.assert_array_less(np.abs(raster.decode_velocity(raster.encode_velocity(v)) - v), 0.5 * step + 1e-9)
    assert raster.encode_velocity(0.0) == 128
    assert raster.encode_velocity(1e3) == 255 and raster.encode_velocity(-1e3) == 1

    ras = raster.Rasterizer(empty_map)
    h = 1.0
    fwd, left = np.array([math.cos(h), math.sin(h)]), np.array([math.sin(h), -math.cos(h)])
    pose = (5.0, 5.0, h)
    same_dir = {"xy": np.array(pose[:2]) + 12.0 * fwd, "heading": h, "velocity": 7.0 * fwd}
    crossing = {"xy": np.array(pose[:2]) + 20.0 * fwd + 8.0 * left, "heading": h, "velocity": -5.0 * left}
    view = ras.ego_view(pose, objects([same_dir, crossing]))
    r, c = pixel_of(spaces.EGO_GRID, pose, same_dir["xy"])
    assert abs(raster.decode_velocity(view[EGO["vx"], r, c]) - 7.0) <= step
    assert abs(raster.decode_velocity(view[EGO["vy"], r, c])) <= step
    r, c = pixel_of(spaces.EGO_GRID, pose, crossing["xy"])
    assert abs(raster.decode_velocity(view[EGO["vx"], r, c])) <= step
    assert abs(raster.decode_velocity(view[EGO["vy"], r, c]) + 5.0) <= step  # moving to the visual right
    drawn = view[EGO["vehicles"]] > 0
    assert (view[EGO["vx"]][~drawn] == 128).all() and (view[EGO["vy"]][~drawn] == 128).all()


def test_route_band_handle_and_array_agree(empty_map):
    ras = raster.Rasterizer(empty_map, route_width=4.0)
    h = 0.3
    pose = (2.0, 1.0, h)
    route = frame_to_world(np.array([[-20.0, 0.0], [0.0, 0.0], [15.0, 0.0], [40.0, 25.0]]), pose)
    a = ras.ego_view(pose, raster.Objects.empty(), route=route)[EGO["route"]]
    b = ras.ego_view(pose, raster.Objects.empty(), route=ras.prepare_route(route))[EGO["route"]]
    np.testing.assert_array_equal(a, b)
    centres = spaces.EGO_GRID.cell_centres()
    on_straight = (np.abs(centres[..., 1]) < 1.6) & (centres[..., 0] < 14.0)
    off_route = (np.abs(centres[..., 1]) > 2.6) & (centres[..., 0] < 14.0)
    assert (a[on_straight] == 255).all() and (a[off_route] == 0).all()
    assert a[0].any()  # the turn towards the visual left reaches the top edge
    assert ras.ego_view(pose, raster.Objects.empty())[EGO["route"]].max() == 0


def test_from_road_intersection_drivable_and_lane_lines(intersection_map):
    smap = intersection_map
    assert len(smap.lanes) == 20 and len(smap.lane_lines) > 0
    ras = raster.Rasterizer(smap)
    rsu_pose = (0.0, 0.0, 0.0)
    rsu = ras.rsu_view(rsu_pose, raster.Objects.empty())
    grid = spaces.RSU_GRID
    checked = 0
    for lane in smap.lanes:
        for p in lane[::4]:
            r, c = pixel_of(grid, rsu_pose, p)
            if 0 <= r < grid.height and 0 <= c < grid.width:
                assert rsu[RSU["drivable"], r, c] == 255, p
                checked += 1
    assert checked > 50
    for off_road in [(26.0, 26.0), (-26.0, 26.0), (26.0, -26.0), (-26.0, -26.0)]:  # >= 20 m from any lane edge
        r, c = pixel_of(grid, rsu_pose, off_road)
        assert rsu[RSU["drivable"], r, c] == 0 and rsu[RSU["lane_lines"], r, c] == 0
    # Lane lines: the continuous border of the incoming lane at x = 2, y > 11 (world x = 4) is drawn
    # (within a pixel), its centre between the lines is not.
    for y in (15.0, 25.0):
        r, c = pixel_of(grid, rsu_pose, (4.0, y))
        assert rsu[RSU["lane_lines"], r - 1 : r + 2, c - 1 : c + 2].any()
        r, c = pixel_of(grid, rsu_pose, (2.0, y))
        assert rsu[RSU["lane_lines"], r, c] == 0
    # Ego view on the same map: lane centres ahead are drivable; 20 m to the side is not.
    lane = smap.lanes[0]
    d = lane[-1] - lane[-20]
    pose = (*lane[-20], math.atan2(d[1], d[0]))
    ego = ras.ego_view(pose, raster.Objects.empty())
    r, c = pixel_of(spaces.EGO_GRID, pose, lane[-10])
    assert ego[EGO["drivable"], r, c] == 255
    side = frame_to_world(np.array([5.0, 20.0]), pose)
    r, c = pixel_of(spaces.EGO_GRID, pose, side)
    assert ego[EGO["drivable"], r, c] == 0
    # Painted lines are continuous at the view resolution along a straight lane: every row crossing one.
    rows_with_line = np.nonzero(ego[EGO["lane_lines"]][:, W // 2 - 6 : W // 2 + 6].any(axis=1))[0]
    assert len(rows_with_line) > 0.9 * H


def test_band_rasteriser_matches_brute_force():
    rng = np.random.default_rng(3)
    win = raster._WorldWindow(-10.3, -7.1, 0.25, 80, 70)
    cx = win.x0 + (np.arange(win.nx) + 0.5) * win.res
    cy = win.y0 + (np.arange(win.ny) + 0.5) * win.res
    pts = np.stack(np.meshgrid(cx, cy, indexing="ij"), axis=-1)
    for _ in range(20):
        lines = [rng.uniform(-12, 12, (rng.integers(1, 6), 2)) for _ in range(3)]
        lines.append(np.array([[0.0, -3.0], [0.0, 0.0], [0.0, 5.0]]))  # vertical, with a collinear vertex
        hws = list(rng.uniform(0.1, 3.0, len(lines)))
        want = np.zeros((win.nx, win.ny), dtype=bool)
        for line, hw in zip(lines, hws):
            line = np.concatenate([line, line]) if len(line) == 1 else line
            for a, b in zip(line[:-1], line[1:]):
                d = b - a
                t = np.clip(((pts - a) @ d) / max(d @ d, 1e-12), 0.0, 1.0)
                want |= ((pts - a - t[..., None] * d) ** 2).sum(axis=-1) <= hw * hw
        np.testing.assert_array_equal(raster._rasterise_bands(win, lines, hws), want)


def test_rsu_sensor_inside_building_sees_nothing():
    ras = raster.Rasterizer(raster.StaticMap([], [], [], [square(0.0, 0.0, 3.0)]))
    assert not ras.visibility((0.0, 0.0, 0.0), spaces.RSU_GRID, raster.Objects.empty(), use_objects=False).any()
    vis = ras.visibility((10.0, 0.0, 0.0), spaces.RSU_GRID, raster.Objects.empty(), use_objects=False)
    assert vis.mean() > 0.5


def pedestrian(xy, **kw) -> dict:
    return {"xy": xy, "length": 0.6, "width": 0.6, "vru": True, **kw}


def test_vru_margin_grows_seen_vrus_only_and_leaves_everything_else_alone(empty_map):
    pose = (0.0, 0.0, 0.0)
    scene = objects([{"xy": (10.0, 0.0)}, pedestrian((20.0, 6.0)), cyclist((15.0, -9.0))])
    plain = raster.Rasterizer(empty_map).ego_view(pose, scene)
    grown = raster.Rasterizer(empty_map, vru_margin=1.0).ego_view(pose, scene)
    # a 0.6 m pedestrian is one 0.75 m pixel; grown by 1 m a side it covers the pixel centres within
    # its 2.6 m square: at least 3 x 3 of them
    ped = np.zeros((H, W), bool)
    r, c = pixel_of(spaces.EGO_GRID, pose, (20.0, 6.0))
    ped[r - 3:r + 4, c - 3:c + 4] = True
    assert (plain[EGO["vrus"]] & ped).sum() == 1
    assert (grown[EGO["vrus"]] & ped).sum() >= 9
    assert (grown[EGO["vrus"]] >= plain[EGO["vrus"]]).all()  # only ever adds pixels
    # the grown cyclist pixels carry its velocity code where it is drawn; cars and static layers do not move
    for name in ("drivable", "lane_lines", "vehicles", "visibility"):
        assert (grown[EGO[name]] == plain[EGO[name]]).all(), name
    zero = raster.Rasterizer(empty_map, vru_margin=0.0).ego_view(pose, scene)
    assert (zero == plain).all()
    with pytest.raises(ValueError, match="vru_margin"):
        raster.Rasterizer(empty_map, vru_margin=-0.5)


def test_vru_margin_never_reveals_a_hidden_vru_nor_draws_into_shadow():
    pose = (0.0, 0.0, 0.0)
    building = square(10.0, 0.0, 2.0)  # 8..12 m straight ahead, 4 m wide
    # hidden: straight behind the building; peeking: its true box is seen, its grown box reaches into the shadow
    hidden = objects([pedestrian((20.0, 0.0))])
    ras = raster.Rasterizer(raster.StaticMap([], [], [], [building]), vru_margin=1.5)
    assert not ras.ego_view(pose, hidden)[EGO["vrus"]].any()
    peeking = objects([pedestrian((20.0, 5.6))])
    view = ras.ego_view(pose, peeking)
    assert view[EGO["vrus"]].any()
    assert not (view[EGO["vrus"]].astype(bool) & ~view[EGO["visibility"]].astype(bool)).any()


def test_env_vru_margin_reaches_both_rasters():
    from d2p_rl.envs import V2XParallelEnv
    from d2p_rl.envs.config import EnvConfig

    counts = {}
    for m in (0.0, 1.0):
        env = V2XParallelEnv(EnvConfig(scenario="ghost_pedestrian", n_vehicles=1, vru_margin=m))
        env.reset(seed=10000)
        rsu = ego = 0
        for _ in range(25):  # the pedestrian appears to the RSU ~2 s in and to the ego ~1.2 s later
            env.step({a: np.zeros(env.action_space(a).shape, np.float32) + np.linspace(0.5, 5.0, 10)[:, None]
                      * np.array([1.0, 0.0], np.float32) if a.startswith("vehicle") else env.action_space(a).sample()
                      for a in env.agents})
            rsu += int((env.rsu_history[-1][RSU["vrus"]] > 0).sum())
            ego += int((env.vehicles["vehicle_0"].history[-1][EGO["vrus"]] > 0).sum())
        counts[m] = (rsu, ego)
    assert counts[0.0][0] > 0 and counts[1.0][0] >= 5 * counts[0.0][0]
    with pytest.raises(ValueError, match="env.vru_margin"):
        EnvConfig(vru_margin=-1.0)


def test_route_priority_draws_the_route_band_at_its_junction_lane_priority():
    """``env.route_priority=1`` draws each vehicle's route at 255 * (p + 1) / 4 (p its junction lane's priority:
    3 major straight or right, 2 major left, 1 minor straight or right, 0 minor left) on the same pixels as
    ``route_priority=0``, which draws every route at 255; halfway weights go halfway."""
    from d2p_rl.envs import V2XParallelEnv
    from d2p_rl.envs.config import EnvConfig
    from d2p_rl.envs.raster import route_value

    layers, seen = {}, set()
    for w in (0.0, 0.5, 1.0):
        env = V2XParallelEnv(EnvConfig(scenario="any", n_vehicles=4, route_priority=w))
        obs, _ = env.reset(seed=3)
        net = env.world.road.network
        for a, v in env.vehicles.items():
            p = net.get_lane(v.route.junction_lane).priority
            layer = obs[a]["bev"][-1, EGO["route"]]
            values = set(np.unique(layer).tolist())
            want = round(255 * (1 - w * (1 - (p + 1) / 4)))
            assert values == {0, want}, (a, w, p, values)
            assert route_value(net, v.route.junction_lane, w) == want
            layers[(a, w)] = layer > 0
            seen.add(p)
    for a in env.vehicles:
        assert np.array_equal(layers[(a, 0.0)], layers[(a, 1.0)])  # the same band, another value
    assert len(seen) >= 2  # the seed gives routes of different priorities (the values above differ)
    with pytest.raises(ValueError, match="env.route_priority"):
        EnvConfig(route_priority=1.5)
