"""Every named planner variant builds, trains one step and handles a missing RSU message cleanly."""

import math

import pytest
import torch
from omegaconf import OmegaConf

from d2p_rl import spaces
from d2p_rl.model import PlannerConfig, build_planner, load_planner_config
from d2p_rl.model.bench import random_observation
from d2p_rl.model.config import CONFIG_DIR
from d2p_rl.model.decoder import EGO, ROAD, TARGET
from d2p_rl.model.encoder import raster_to_float
from d2p_rl.model.fusion import rsu_link

VARIANTS = ["default", "single", "late_fusion", "perception_fusion", "d2p_late", "no_moe", "no_purify", "no_ar"]
TWO_STREAM = {"default", "d2p_late", "no_moe", "no_purify", "no_ar"}


LATE_MERGE_OVERLAYS = ("late_self", "late_sync", "late_align")


def _tiny(variant: str):
    torch.manual_seed(0)
    return build_planner(load_planner_config("tiny", variant))


def test_every_named_yaml_loads_and_names_itself():
    names = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))
    assert set(VARIANTS + ["paper", "tiny"]) <= set(names)
    for name in names:
        if name in LATE_MERGE_OVERLAYS:  # settings of the late merge: refused without it (test_latency_shift.py)
            cfg = load_planner_config("d2p_late", name)
            assert isinstance(cfg, PlannerConfig) and cfg.name == f"d2p_late+{name}"
            continue
        cfg = load_planner_config(name)
        assert isinstance(cfg, PlannerConfig) and cfg.name == name
    assert load_planner_config("default") == PlannerConfig()  # default.yaml spells out the dataclass defaults
    assert load_planner_config("tiny+no_moe").name == "tiny+no_moe"
    assert load_planner_config("paper").d_model == 256
    assert load_planner_config("paper").road_motion.out_channels == 256


def test_structured_config_round_trip_and_validation():
    merged = OmegaConf.merge(OmegaConf.structured(PlannerConfig), OmegaConf.load(CONFIG_DIR / "no_moe.yaml"))
    cfg = OmegaConf.to_object(merged)
    assert cfg.ego_tokenizer.ffn.kind == "dense"
    with pytest.raises(ValueError, match="fusion"):
        load_planner_config("tiny", overrides=["fusion=early"])
    with pytest.raises(ValueError, match="top_k"):
        load_planner_config("tiny", overrides=["road_tokenizer.ffn.top_k=7"])
    with pytest.raises(ValueError, match="n_heads"):
        load_planner_config("tiny", overrides=["decoder.n_heads=3"])
    with pytest.raises(ValueError, match="stride"):
        build_planner(load_planner_config("tiny", overrides=["ego_encoder.strides=[3]"]))
    with pytest.raises(ValueError, match="unknown config"):
        load_planner_config("no_such_model")


@pytest.mark.parametrize("variant", VARIANTS)
def test_variant_forward_backward_and_outputs(variant: str):
    planner = _tiny(variant)
    cfg = planner.cfg
    B = 3
    obs = random_observation(B, generator=torch.Generator().manual_seed(1))
    out = planner(obs)
    T_f = spaces.T_FUTURE
    assert out.waypoints.shape == (B, T_f, 2)
    assert out.fusion_attention.shape == (B, T_f, 2)
    assert (out.fusion_attention >= 0).all() and (out.fusion_attention.sum(-1) <= 1 + 1e-5).all()
    assert out.context.shape == (B, planner.n_context, cfg.d_model)
    assert out.context_mask.shape == (B, planner.n_context) and out.context_mask.all()
    assert out.token_types[0] == TARGET
    n_road = int((out.token_types == ROAD).sum())
    assert n_road == (cfg.road_tokenizer.n_tokens if variant in TWO_STREAM else 0)
    assert int((out.token_types == EGO).sum()) == cfg.ego_tokenizer.n_tokens
    names = {"ego", "road"} if variant in TWO_STREAM else {"ego"}
    if variant == "no_moe":
        names = set()
    assert set(out.router_logits) == set(out.expert_indices) == names
    for name in names:
        k = cfg.ego_tokenizer.n_tokens if name == "ego" else cfg.road_tokenizer.n_tokens
        assert out.router_logits[name].shape == (B, k, cfg.ego_tokenizer.ffn.n_experts)
        assert out.expert_indices[name].shape == (B, k, cfg.ego_tokenizer.ffn.top_k)
    loss = out.waypoints.abs().mean() + sum(v.square().mean() for v in out.router_logits.values())
    loss.backward()
    groups = planner.param_groups()
    assert all(p.grad is not None for p in groups["decoder"])
    assert all(
        p.grad is not None and torch.isfinite(p.grad).all()
        for p in planner.parameters()
        if p.grad is not None
    )


@pytest.mark.parametrize("variant", VARIANTS)
def test_rsu_invalid_is_finite_and_ignores_rsu_content(variant: str):
    planner = _tiny(variant).eval()
    g = torch.Generator().manual_seed(2)
    obs = random_observation(2, generator=g, rsu_valid=0.0)
    other = dict(obs)
    other["rsu_bev"] = torch.randint(0, 256, obs["rsu_bev"].shape, generator=g).to(torch.uint8)
    other["rsu_pose"] = torch.full_like(obs["rsu_pose"], math.nan)  # a missing message may carry garbage
    other["rsu_age"] = torch.full_like(obs["rsu_age"], math.inf)
    with torch.no_grad():
        a, b = planner(obs), planner(other)
    assert torch.isfinite(a.waypoints).all() and torch.isfinite(b.waypoints).all()
    torch.testing.assert_close(a.waypoints, b.waypoints, atol=1e-6, rtol=1e-6)
    assert torch.isfinite(b.context).all()
    assert (a.fusion_attention[..., 1] == 0).all()
    road = a.token_types == ROAD
    assert not a.context_mask[:, road].any()
    if variant != "single":  # with a valid message the RSU does change the plan
        obs_valid = dict(obs, rsu_valid=torch.ones_like(obs["rsu_valid"]))
        with torch.no_grad():
            c = planner(obs_valid)
        assert (c.waypoints - a.waypoints).abs().max() > 1e-6


@pytest.mark.parametrize("variant", ["default", "late_fusion", "perception_fusion", "d2p_late", "single"])
def test_road_stream_encoded_once_equals_per_vehicle(variant: str):
    planner = _tiny(variant).eval()
    n = 3
    obs = random_observation(n, generator=torch.Generator().manual_seed(3))
    message = obs["rsu_bev"][:1]
    obs["rsu_bev"] = message.expand(n, *message.shape[1:]).clone()
    shared_obs = {k: v for k, v in obs.items() if k != "rsu_bev"}
    with torch.no_grad():
        each = planner(obs)
        once = planner(shared_obs, road=planner.encode_road(message))
    torch.testing.assert_close(once.waypoints, each.waypoints, atol=1e-5, rtol=1e-5)


def test_param_groups_partition_and_router_is_the_gates():
    for variant in ("default", "no_moe", "no_ar", "perception_fusion", "d2p_late"):
        planner = _tiny(variant)
        groups = planner.param_groups()
        assert {"decoder", "router"} <= set(groups)
        ids = [id(p) for ps in groups.values() for p in ps]
        assert len(ids) == len(set(ids)) == len(list(planner.parameters()))
        gates = [m.gate.weight for m in planner.modules() if hasattr(m, "gate")]
        assert {id(p) for p in groups["router"]} == {id(p) for p in gates}
        assert {id(p) for p in groups["decoder"]} == {id(p) for p in planner.head.parameters()}
        assert len(groups["decoder"]) > 0
    assert len(_tiny("no_moe").param_groups()["router"]) == 0
    assert len(_tiny("default").param_groups()["router"]) == 2  # one gate per tokenizer


def test_raster_to_float_converts_once_to_the_autocast_dtype():
    """Under bf16 autocast the raster goes straight to bf16 with the very values the fp32 path would give the
    encoder's conv after autocast's cast; outside autocast it is the fp32 x / 255 of the spaces contract."""
    from d2p_rl.model.encoder import raster_to_float

    x = torch.randint(0, 256, (2, 5, 7, 64, 64), dtype=torch.uint8)
    x[0, 0, 0, 0, :2] = torch.tensor([0, 255], dtype=torch.uint8)
    ref = x.to(torch.float32) / 255.0
    out = raster_to_float(x)
    assert out.dtype == torch.float32 and torch.equal(out, ref)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        half = raster_to_float(x)
    assert half.dtype == torch.bfloat16
    assert torch.equal(half, ref.to(torch.bfloat16))
    assert half.min() == 0 and half.max() == 1


def test_rasters_reach_the_convs_channels_last():
    """The layout the encoders' and MotionNetworks' oneDNN convs are fast on (results, session 39): the float
    raster is channels-last per frame, the [features; occupancy] maps are channels_last_3d once transposed to
    the Conv3d layout, and the values are those of the plain layout."""
    from d2p_rl.model.encoder import raster_to_float

    x = torch.randint(0, 256, (2, 5, 8, 64, 64), dtype=torch.uint8)
    out, plain = raster_to_float(x), raster_to_float(x, channels_last=False)
    assert out.shape == plain.shape == x.shape and torch.equal(out, plain)
    assert out.reshape(10, 8, 64, 64).is_contiguous(memory_format=torch.channels_last)
    assert plain.is_contiguous()
    stream = _tiny("default").fusion.ego.stream
    y = stream(out)  # (B, T, C, h, w)
    assert y.transpose(1, 2).is_contiguous(memory_format=torch.channels_last_3d)
    torch.testing.assert_close(y, stream(plain))


def test_d2p_late_merges_an_rsu_only_object_into_the_ego_stream_input():
    """``planning_late``'s ego stream reads the raster ``late_fusion`` builds (the same merge), while the road
    stream is D2P's."""
    d2p_late, late = _tiny("d2p_late").eval(), _tiny("late_fusion").eval()
    obs = random_observation(2, generator=torch.Generator().manual_seed(4))
    valid, pose = rsu_link(obs)
    road = d2p_late.encode_road(obs["rsu_bev"])
    merged = d2p_late.fusion.ego_raster(obs, road, valid, pose)
    expected = late.fusion.merge(obs["bev"], late.encode_road(obs["rsu_bev"]), valid, pose, obs["rsu_age"].reshape(-1))
    torch.testing.assert_close(merged, expected)
    assert not torch.equal(merged, raster_to_float(obs["bev"]))
    assert road[0].shape[1] == d2p_late.cfg.road_motion.out_channels
