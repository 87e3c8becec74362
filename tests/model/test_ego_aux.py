"""The auxiliary ego-occupancy head (``PlannerConfig.ego_aux``): where its target puts a pedestrian (the ego
stream's own input, the RSU's objects drawn in for the late-merging fusions), that it reads the ego tokens only,
and the refusals."""

import pytest
import torch

from d2p_rl import spaces
from d2p_rl.imitation.losses import occupancy_bce
from d2p_rl.model import build_planner, load_planner_config
from d2p_rl.model.bench import random_observation
from d2p_rl.model.ego_aux import ego_occupancy_target

VRUS = spaces.EGO_CHANNELS.index("vrus")


def _planner(*names: str):
    torch.manual_seed(0)
    return build_planner(load_planner_config("tiny", *names))


def _empty_observation(rsu_valid: float = 1.0) -> dict[str, torch.Tensor]:
    obs = random_observation(1, "cpu", torch.Generator().manual_seed(0), rsu_valid=rsu_valid)
    obs["bev"] = torch.zeros_like(obs["bev"])
    obs["rsu_bev"] = torch.zeros_like(obs["rsu_bev"])
    obs["rsu_pose"] = torch.zeros_like(obs["rsu_pose"])  # the RSU frame is the ego frame
    return obs


def test_the_target_marks_the_cells_holding_a_set_pixel_of_the_newest_frame():
    frame = torch.zeros(2, len(spaces.EGO_CHANNELS), 64, 64)
    frame[0, VRUS, 9, 17] = 1.0  # cell (1, 2) of an 8 x 8 grid of 8-pixel cells
    frame[0, VRUS, 63, 0] = 0.4  # not set (<= 0.5)
    frame[1, spaces.EGO_CHANNELS.index("vehicles"), 0, 0] = 1.0  # another layer
    target = ego_occupancy_target(frame, torch.tensor([VRUS]), (8, 8))
    assert target.shape == (2, 1, 8, 8)
    assert target[0, 0, 1, 2] == 1 and target.sum() == 1


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_the_threshold_is_pixel_value_128_in_either_dtype(dtype):
    """Under autocast the label is made from the bf16 raster the encoder read: pixel 128 (128 / 255 is 0.5039 in
    bf16) still counts, 127 does not, as in fp32."""
    raw = torch.zeros(1, len(spaces.EGO_CHANNELS), 64, 64, dtype=torch.uint8)
    raw[0, VRUS, 0, 0], raw[0, VRUS, 0, 9], raw[0, VRUS, 9, 0] = 128, 127, 255
    target = ego_occupancy_target((raw.to(dtype) / 255).to(dtype), torch.tensor([VRUS]), (8, 8))
    assert target.dtype == torch.float32
    assert target[0, 0].nonzero().tolist() == [[0, 0], [1, 0]]


def test_the_label_is_the_newest_frame_the_encoder_read_not_a_second_merge():
    """``out.ego_frame`` is a view of the merged raster the ego encoder read: the label equals a merge of the
    newest frame alone, bit for bit (each frame is merged on its own)."""
    from d2p_rl.model.fusion import rsu_link

    planner = _planner("d2p_late", "ego_aux").eval()
    obs = random_observation(3, "cpu", torch.Generator().manual_seed(6))
    out = planner(obs)
    merge, (valid, pose) = planner.fusion.merge, rsu_link(obs)
    age = obs["rsu_age"].reshape(-1)
    alone = merge(obs["bev"][:, -1:], merge.encode(obs["rsu_bev"][:, -1:]), valid, pose, age)[:, 0]
    assert torch.equal(out.ego_frame, alone)
    assert torch.equal(planner.ego_aux_label(out), ego_occupancy_target(alone, planner.ego_aux.index,
                                                                        planner.ego_aux.size))


@pytest.mark.parametrize("fusion", ["default", "d2p_late"])
def test_the_label_is_what_the_ego_stream_reads(fusion):
    """The plain D2P ego stream reads its own raster only; d2p_late's also reads the RSU's pedestrians, drawn in
    where the observed pose puts them, and only while the message is valid. Older frames do not count."""
    planner = _planner("ego_aux") if fusion == "default" else _planner("d2p_late", "ego_aux")
    r, c = 20, 30  # an RSU pixel; with the identity pose it lies at (x, y) = (11.5, 1.5) m in the ego frame
    g, e = spaces.RSU_GRID, spaces.EGO_GRID
    x, y = g.x_max - (r + 0.5) * g.res, g.y_max - (c + 0.5) * g.res
    size = planner.ego_aux.size
    cell = (int((e.x_max - x) / e.res) // (e.height // size[0]), int((e.y_max - y) / e.res) // (e.width // size[1]))
    for valid in (1.0, 0.0):
        obs = _empty_observation(valid)
        obs["bev"][0, -1, VRUS, 60, 5] = 255  # the ego's own pedestrian, newest frame
        obs["bev"][0, 0, VRUS, 5, 60] = 255  # an older frame: not the label's
        obs["rsu_bev"][0, -1, spaces.RSU_CHANNELS.index("vrus"), r, c] = 255
        target = planner.ego_aux_label(planner(obs))
        assert target.shape == (1, 1, *size)
        assert target[0, 0, 60 // 8, 5 // 8] == 1
        assert target[0, 0, 5 // 8, 60 // 8] == 0
        merged = fusion == "d2p_late" and valid > 0
        assert target[0, 0][cell] == (1 if merged else 0)
        assert target.sum() == (2 if merged else 1)


def test_the_head_reads_the_ego_tokens_only():
    planner = _planner("ego_aux").eval()
    obs = random_observation(2, "cpu", torch.Generator().manual_seed(1))
    out = planner(obs)
    assert out.ego_occupancy.shape == (2, 1, *planner.ego_aux.size) and out.road_occupancy is None
    other_rsu = dict(obs, rsu_bev=torch.randint_like(obs["rsu_bev"], 0, 256))
    torch.testing.assert_close(planner(other_rsu).ego_occupancy, out.ego_occupancy)  # the RSU raster: no
    other_ego = dict(obs, bev=torch.randint_like(obs["bev"], 0, 256))
    assert not torch.allclose(planner(other_ego).ego_occupancy, out.ego_occupancy)  # the ego raster: yes
    planner.zero_grad()
    every = torch.ones(2, dtype=torch.bool)
    occupancy_bce(out.ego_occupancy, planner.ego_aux_label(out), every).backward()
    groups = planner.param_groups()
    assert groups["aux"] and all(p.grad is not None for p in groups["aux"])
    untouched = groups["decoder"] + list(planner.fusion.road_tokenizer.parameters())
    assert all(p.grad is None or not p.grad.any() for p in untouched)
    assert any(p.grad is not None and p.grad.any() for p in planner.fusion.ego.tokenizer.parameters())


def test_without_the_head_there_is_no_output_and_no_label():
    planner = _planner()
    assert planner.ego_aux is None and planner.param_groups()["aux"] == []
    obs = random_observation(1, "cpu", torch.Generator().manual_seed(0))
    assert planner(obs).ego_occupancy is None
    with pytest.raises(ValueError, match="ego_aux.channels"):
        planner.ego_aux_label(planner(obs))


@pytest.mark.parametrize("names", [("single", "ego_aux"), ("late_fusion", "ego_aux"),
                                   ("perception_fusion", "ego_aux")])
def test_every_fusion_builds_the_head_and_its_label(names):
    planner = _planner(*names).eval()
    obs = random_observation(2, "cpu", torch.Generator().manual_seed(2))
    out = planner(obs)
    assert out.ego_occupancy.shape == planner.ego_aux_label(out).shape == (2, 1, *planner.ego_aux.size)


def test_bad_ego_aux_configs_are_refused():
    with pytest.raises(ValueError, match="EgoAuxConfig.channels = 'route'.*allowed values"):
        load_planner_config("tiny", overrides=["ego_aux.channels=[route]"])
    with pytest.raises(ValueError, match="names a channel twice"):
        load_planner_config("tiny", overrides=["ego_aux.channels=[vrus,vrus]"])
