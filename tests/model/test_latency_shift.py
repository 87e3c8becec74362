"""Latency compensation of the late merge (``warp.latency_shift``, ``LateFusionConfig.compensate_latency``): each
RSU object moves by its own velocity times the message's age, so a frame received late shows where the objects
are now."""

import numpy as np
import pytest
import torch

from d2p_rl import spaces
from d2p_rl.config import merge_config, to_dict
from d2p_rl.envs import POLICIES, parallel_env
from d2p_rl.envs.raster import encode_velocity
from d2p_rl.model import build_planner, load_planner_config
from d2p_rl.model.bench import random_observation
from d2p_rl.model.config import PlannerConfig
from d2p_rl.model.fusion import rsu_link
from d2p_rl.model.warp import latency_shift

GRID = spaces.RSU_GRID  # 1 m/px
SCALE = spaces.VELOCITY_SCALE
R = spaces.RSU_CHANNELS
LATE = [R.index(c) for c in ("vehicles", "vrus", "vx", "vy")]  # the merge's layers, in its order


def _empty(B: int = 1, T: int = 2) -> torch.Tensor:
    """(B, T, 4, H, W) late layers with nothing drawn: objects 0, velocity codes 128 (v = 0)."""
    layers = torch.zeros(B, T, 4, *GRID.shape, dtype=torch.uint8)
    layers[:, :, 2:] = 128
    return layers


def _draw(layers: torch.Tensor, b: int, rows: slice, cols: slice, v: tuple[float, float], layer: int = 0,
          t: int | slice = slice(None)) -> None:
    layers[b, t, layer, rows, cols] = 255
    code = encode_velocity(np.array(v))
    layers[b, t, 2, rows, cols], layers[b, t, 3, rows, cols] = int(code[0]), int(code[1])


@pytest.mark.parametrize("v, shift", [((10.0, 0.0), (-6, 0)), ((0.0, -5.0), (0, 3)), ((-4.0, 4.0), (2, -2))])
def test_an_object_moves_rigidly_by_its_velocity_times_the_age(v, shift):
    """x forward is up a row and y left is left a column (``RasterGrid``); the velocity codes move with the
    object and its old pixels are empty; each frame of the history moves by its own drawn velocity (frame 0 holds
    the object standing)."""
    layers = _empty()
    _draw(layers, 0, slice(30, 32), slice(20, 24), (0.0, 0.0), t=0)
    _draw(layers, 0, slice(30, 32), slice(20, 24), v, t=1)
    out = latency_shift(layers, torch.tensor([0.6]), 2, GRID, SCALE)
    expected = _empty()
    dr, dc = shift
    _draw(expected, 0, slice(30, 32), slice(20, 24), (0.0, 0.0), t=0)
    _draw(expected, 0, slice(30 + dr, 32 + dr), slice(20 + dc, 24 + dc), v, t=1)
    assert torch.equal(out, expected)


def test_each_message_moves_by_its_own_age_and_age_zero_changes_nothing():
    layers = _empty(3)
    for b in range(3):
        _draw(layers, b, slice(40, 42), slice(10, 12), (5.0, 0.0))
    out = latency_shift(layers, torch.tensor([0.0, 0.2, 0.6]), 2, GRID, SCALE)
    rows = [out[b, -1, 0].nonzero()[:, 0].unique().tolist() for b in range(3)]
    assert rows == [[40, 41], [39, 40], [37, 38]]  # 0, 1 and 3 m forward
    obs = random_observation(4, generator=torch.Generator().manual_seed(0))
    random_layers = obs["rsu_bev"][:, :, LATE]
    assert torch.equal(latency_shift(random_layers, torch.zeros(4), 2, GRID, SCALE), random_layers)


def test_an_object_that_leaves_the_window_is_gone_and_objects_landing_together_keep_both_layers():
    layers = _empty()
    _draw(layers, 0, slice(1, 3), slice(5, 7), (10.0, 0.0))  # 6 m forward from row 1: out of the window
    _draw(layers, 0, slice(50, 51), slice(30, 31), (5.0, 0.0))  # a car moving 3 rows up ...
    _draw(layers, 0, slice(47, 48), slice(30, 31), (0.0, 0.0), layer=1)  # ... onto a standing pedestrian
    out = latency_shift(layers, torch.tensor([0.6]), 2, GRID, SCALE)
    expected = _empty()
    _draw(expected, 0, slice(47, 48), slice(30, 31), (5.0, 0.0))  # only the car that stayed in, its velocity ...
    expected[0, :, 1, 47, 30] = 255  # ... over the pedestrian, kept under it
    assert torch.equal(out, expected)


def test_many_objects_landing_together_give_one_deterministic_result():
    """Dense random layers (about half the pixels hold an object, so most land on one another): repeated calls on
    two threads agree bit for bit and with one thread (fc95483's plain ``index_put`` of the velocities left the
    winner of a pixel to the threads; this does not always catch that, the expected tensors above pin the winner)."""
    obs = random_observation(8, generator=torch.Generator().manual_seed(3))
    layers, age = obs["rsu_bev"][:, :, LATE], obs["rsu_age"].reshape(8)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        first = latency_shift(layers, age, 2, GRID, SCALE)
        torch.set_num_threads(2)
        for _ in range(5):
            assert torch.equal(latency_shift(layers, age, 2, GRID, SCALE), first)
    finally:
        torch.set_num_threads(threads)
    assert not torch.equal(first, layers)


def _merge(compensate: bool):
    cfg = load_planner_config("tiny", "d2p_late")
    cfg.late.compensate_latency = compensate
    torch.manual_seed(0)
    return build_planner(cfg).fusion.merge


def test_the_compensated_merge_merges_the_shifted_layers():
    """With ``compensate_latency`` the merge equals the plain merge of the shifted layers; a fresh message (age 0)
    is merged as without it; one message shared by every vehicle equals per-vehicle copies of it."""
    on, off = _merge(True), _merge(False)
    B = 4
    obs = random_observation(B, generator=torch.Generator().manual_seed(1))
    obs["rsu_age"] = torch.tensor([[0.6], [0.0], [0.4], [0.6]])
    obs["rsu_valid"][3] = 0.0
    valid, pose = rsu_link(obs)
    age = obs["rsu_age"].reshape(B)
    road = on.encode(obs["rsu_bev"])
    out = on(obs["bev"], road, valid, pose, age)
    shifted = latency_shift(road, torch.where(valid, age, 0.0), 2, GRID, SCALE)
    assert torch.equal(out, off(obs["bev"], shifted, valid, pose, age))
    plain = off(obs["bev"], road, valid, pose, age)
    assert torch.equal(out[[1, 3]], plain[[1, 3]]) and not torch.equal(out[0], plain[0])
    shared = on(obs["bev"], road[:1], valid, pose, age)
    assert torch.equal(shared, on(obs["bev"], road[:1].repeat(B, 1, 1, 1, 1), valid, pose, age))


def test_old_configs_do_not_compensate_and_a_fusion_without_the_merge_refuses_it():
    """A checkpoint's model_config from before the switch lacks it and must rebuild the merge it was trained
    with; the recipe's model composes it on; a planner without the late merge would ignore it, so it is refused."""
    assert PlannerConfig().late.compensate_latency is False
    old = to_dict(load_planner_config("default", "d2p_late", "ego_aux"))
    del old["late"]["compensate_latency"]  # a model_config saved before the switch existed
    assert merge_config(PlannerConfig, old).late.compensate_latency is False
    with pytest.raises(ValueError, match=r"compensate_latency.*\['vx', 'vy'\]"):
        load_planner_config("d2p_late", "late_sync", overrides=["late.velocity_channels=[vy,vx]"])
    assert load_planner_config("default", "d2p_late", "ego_aux", "late_sync").late.compensate_latency is True
    for names in (("single", "late_sync"), ("late_sync",), ("single", "late_self")):
        with pytest.raises(ValueError, match=r"late\.(compensate_latency|self_box).*fusion = '(none|planning)'"):
            load_planner_config("tiny", *names)


def test_the_recipes_planner_trains_under_autocast():
    """The recipe's model (tiny size) with compensation: a bf16 forward and backward give finite gradients, and
    the ego stream read the shifted objects (its input differs from the uncompensated planner's)."""
    torch.manual_seed(0)
    planner = build_planner(load_planner_config("tiny", "d2p_late", "ego_aux", "late_sync"))
    torch.manual_seed(0)
    plain = build_planner(load_planner_config("tiny", "d2p_late", "ego_aux"))
    obs = random_observation(3, generator=torch.Generator().manual_seed(4), rsu_valid=1.0)
    obs["rsu_age"] = torch.full((3, 1), 0.6)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out, ref = planner(obs), plain(obs)
    out.waypoints.float().abs().mean().backward()
    grads = [p.grad for p in planner.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert not torch.equal(out.ego_frame, ref.ego_frame)


def test_a_late_frame_compensated_is_closer_to_the_rsus_frame_of_now():
    """In the env at 600 ms of latency, the vehicles of the frame a vehicle receives, each moved by its drawn
    velocity times ``rsu_age``, overlap the RSU's current frame's vehicles far more than the frame as received."""
    env = parallel_env(n_vehicles=2, scenario="dense_traffic", channel={"latency_ms": 600, "packet_loss": 0.0},
                       intent="none")
    obs, _ = env.reset(seed=0)
    policy = POLICIES["route"]()
    veh = R.index("vehicles")
    inter = {"raw": 0, "shifted": 0}
    union = {"raw": 0, "shifted": 0}
    for _ in range(30):
        obs, *_ = env.step(policy.act(env, obs))
        o = obs.get("vehicle_0")
        if o is None or o["rsu_valid"][0] < 1:
            continue
        now = torch.from_numpy(env.rsu_history[-1][veh] > 127)
        late = torch.from_numpy(o["rsu_bev"][None, :, LATE])  # (1, T, 4, H, W)
        moved = latency_shift(late, torch.from_numpy(o["rsu_age"]), 2, GRID, SCALE)
        for name, frame in (("raw", late), ("shifted", moved)):
            drawn = frame[0, -1, 0] > 127
            inter[name] += int((drawn & now).sum())
            union[name] += int((drawn | now).sum())
    iou = {k: inter[k] / union[k] for k in inter}
    assert union["raw"] > 0
    assert iou["shifted"] > 0.5 and iou["shifted"] > iou["raw"] + 0.2, iou  # measured: 0.66 against 0.08
