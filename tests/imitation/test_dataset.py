"""The expert dataset loader: filters, masks, curvature feature, batching and the split by route."""

import shutil

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch.utils.data import DataLoader, Subset

from d2p_rl import spaces as S
from d2p_rl.config import merge_config
from d2p_rl.envs.scoring import STATUS
from d2p_rl.geometry import frame_to_world
from d2p_rl.imitation.collect import CollectConfig, collect, future_labels
from d2p_rl.imitation.dataset import (
    CURVATURE_FEATURES,
    EPISODE_DATA,
    MAX_VEHICLES,
    ConcatExpertDataset,
    ExpertDataset,
    collate,
    episode_dir,
    rebuild_rows,
    split_by_route,
)


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("expert") / "data"
    cfg = merge_config(CollectConfig, {"episodes": 3, "seed": 2, "scenarios": ["dense_traffic", "unprotected_left"],
                                       "env": {"n_vehicles": 3, "duration": 3.0}, "latency_ms": [200, 400],
                                       "packet_loss": [0.0, 0.5], "pose_noise": [0.0, 0.6], "labels": "future",
                                       "perturb": {"prob": 0.0}}, origin="test")
    collect(cfg, out=root)
    return root


def test_items_are_plain_tensors_of_the_contract_and_copies(dataset_root):
    ds = ExpertDataset(dataset_root)
    item = ds[len(ds) // 2]
    assert item["bev"].shape == (S.T_HIST, len(S.EGO_CHANNELS), *S.EGO_GRID.shape)
    assert item["rsu_bev"].shape == (S.T_HIST, len(S.RSU_CHANNELS), *S.RSU_GRID.shape)
    shapes = {"rsu_pose": (3,), "rsu_valid": (1,), "rsu_age": (1,), "target": (2,), "command": (3,), "speed": (1,),
              "waypoints": (S.T_FUTURE, 2), "curvature": (len(CURVATURE_FEATURES),)}
    for key, shape in shapes.items():
        assert item[key].shape == shape and item[key].dtype == torch.float32, key
    assert item["waypoints_valid"].dtype == torch.bool
    for key in ("scenario", "episode", "vehicle", "route_id", "step"):
        assert item[key].shape == () and item[key].dtype == torch.int64
    assert all(type(v) is torch.Tensor for v in item.values())
    before = ds[len(ds) // 2]["speed"].clone()
    item["speed"] += 100.0  # a copy: the memory maps on disk are not touched
    assert torch.equal(ExpertDataset(dataset_root)[len(ds) // 2]["speed"], before)


def test_incomplete_futures_are_masked_and_filtered_by_min_future(dataset_root):
    every = ExpertDataset(dataset_root, exclude_status=(), min_future=0)
    default = ExpertDataset(dataset_root, exclude_status=())
    complete = ExpertDataset(dataset_root, exclude_status=(), min_future=S.T_FUTURE)
    routes = every.routes()
    assert len(every) - len(default) == len(routes)  # the terminal frame of each route has no future
    assert 0 < len(complete) < len(default)
    counts = []
    for i in range(len(every)):
        item = every[i]
        valid = item["waypoints_valid"]
        n = int(valid.sum())
        counts.append(n)
        assert torch.equal(valid, torch.arange(S.T_FUTURE) < n)  # a valid prefix, then missing steps
        if 0 < n < S.T_FUTURE:
            assert torch.equal(item["waypoints"][n:], item["waypoints"][n - 1].expand(S.T_FUTURE - n, 2))
    assert set(counts) == set(range(S.T_FUTURE + 1))  # 3 s episodes end inside every horizon
    assert all(bool(complete[i]["waypoints_valid"].all()) for i in range(len(complete)))


def test_default_filter_drops_vehicles_whose_route_ended_in_a_crash(dataset_root, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(dataset_root, root)
    td = TensorDict.load_memmap(episode_dir(root, 1) / EPISODE_DATA)
    td["routes", "status"][2] = STATUS["crashed"]  # flag vehicle_2 of episode 1 as crashed
    ds = ExpertDataset(root)
    everything = ExpertDataset(root, exclude_status=())
    route = 1 * MAX_VEHICLES + 2
    assert route not in set(ds.route_ids.tolist()) and route in set(everything.route_ids.tolist())
    assert len(everything) - len(ds) == int((everything.route_ids == route).sum())
    with pytest.raises(ValueError, match="exclude_status"):
        ExpertDataset(root, exclude_status=("exploded",))


def test_split_by_route_never_shares_a_route(dataset_root):
    ds = ExpertDataset(dataset_root, exclude_status=(), min_future=0)
    n_routes = len(set(ds.route_ids.tolist()))
    assert n_routes == 9
    for seed in range(5):
        train, val = split_by_route(ds, 0.3, seed)
        assert sorted(train + val) == list(range(len(ds)))
        train_routes = {int(ds.route_ids[i]) for i in train}
        val_routes = {int(ds.route_ids[i]) for i in val}
        assert not train_routes & val_routes
        assert len(val_routes) == round(0.3 * n_routes) and train_routes
        assert {(int(ds[i]["episode"]), int(ds[i]["vehicle"])) for i in val[:: max(1, len(val) // 5)]} <= \
            {(r // MAX_VEHICLES, r % MAX_VEHICLES) for r in val_routes}
    assert split_by_route(ds, 0.3, 1) == split_by_route(ds, 0.3, 1)
    assert len({tuple(split_by_route(ds, 0.3, s)[1]) for s in range(5)}) > 1
    assert split_by_route(ds, 0.0, 0)[1] == []
    assert split_by_route(ds, 0.01, 0)[1]  # at least one validation route
    with pytest.raises(ValueError, match="val_fraction"):
        split_by_route(ds, 1.0, 0)


def test_dataloader_batches_dicts_of_tensors(dataset_root):
    ds = ExpertDataset(dataset_root)
    train, _ = split_by_route(ds, 0.25, 0)
    loader = DataLoader(Subset(ds, train), batch_size=4, shuffle=True, collate_fn=collate, num_workers=1)
    batch = next(iter(loader))
    assert batch["bev"].shape == (4, S.T_HIST, len(S.EGO_CHANNELS), *S.EGO_GRID.shape)
    assert batch["bev"].dtype == torch.uint8
    assert batch["waypoints"].shape == (4, S.T_FUTURE, 2) and batch["route_id"].shape == (4,)
    assert set(batch) >= set(S.VEHICLE_OBS_KEYS) | {"waypoints", "curvature", "scenario", "episode", "vehicle"}


@pytest.mark.parametrize("in_memory", [False, True])
def test_batch_equals_collated_items(dataset_root, in_memory):
    """``batch`` (vectorised over the in-RAM frames) returns exactly what collating items returns, histories
    before step 0 included (ego rows clamped, RSU rows zeroed); ``ConcatExpertDataset.batch`` keeps the order."""
    ds = ExpertDataset(dataset_root, exclude_status=(), min_future=0)
    if in_memory:
        ds.load_into_memory()
    idx = np.random.default_rng(0).permutation(len(ds))[:40]
    idx = np.concatenate([idx, np.nonzero(ds._step.numpy() < S.T_HIST - 1)[0][:5], [-1]])
    ref = collate([ds[int(i)] for i in idx])
    got = ds.batch(idx)
    assert set(ref) == set(got)
    for k in ref:
        assert got[k].dtype == ref[k].dtype and torch.equal(got[k], ref[k]), k
    if in_memory:  # gathered from the channels-last store: (B, T, C, H, W) with the channels innermost in memory
        for k in ("bev", "rsu_bev"):
            assert got[k].shape == ref[k].shape and got[k].movedim(2, -1).is_contiguous(), k
    other = ExpertDataset(dataset_root, exclude_status=(), min_future=5)
    cat = ConcatExpertDataset([ds, other.load_into_memory() if not in_memory else other])
    cidx = np.random.default_rng(1).permutation(len(cat))[:60]
    ref, got = collate([cat[int(i)] for i in cidx]), cat.batch(cidx)
    for k in ref:
        assert torch.equal(got[k], ref[k]), k
    shared = ConcatExpertDataset([ExpertDataset(dataset_root, exclude_status=(), min_future=0),
                                  ExpertDataset(dataset_root, exclude_status=(), min_future=5)]).load_into_memory()
    assert shared._shared_memory()  # one store: a batch across both parts is one gather per key
    got = shared.batch(cidx)
    for k in ref:
        assert got[k].dtype == ref[k].dtype and torch.equal(got[k], ref[k]), k
    with pytest.raises(IndexError):
        ds.batch([len(ds)])


def test_in_memory_frames_keep_the_fields_every_episode_has(dataset_root):
    """A DAgger round written by newer code than the run's may store a field the older episodes lack: loading
    both into memory keeps the common fields instead of failing, and batches stay those of the items."""
    ds = ExpertDataset(dataset_root, exclude_status=(), min_future=0)
    ds._episode(1)["from_newer_code"] = torch.zeros(len(ds._episode(1)["step"]))  # one episode only
    ref = collate([ds[i] for i in range(len(ds))])
    ds.load_into_memory()
    assert "from_newer_code" not in ds._mem
    got = ds.batch(np.arange(len(ds)))
    for k in ref:
        assert torch.equal(got[k], ref[k]), k


def test_episode_subset_and_history_rows(dataset_root):
    ds = ExpertDataset(dataset_root, episodes=[2])
    assert ds.episode_indices == [2] and set(ds.episode.tolist()) == {2}
    rows, before = rebuild_rows(offset=10, step=2, T=5)
    assert rows.tolist() == [10, 10, 10, 11, 12] and before.tolist() == [True, True, False, False, False]
    with pytest.raises(FileNotFoundError, match="manifest"):
        ExpertDataset(dataset_root / "episodes")
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_curvature_feature_of_a_left_arc_and_a_straight_line():
    R, v, dt = 20.0, 8.0, S.POLICY_DT
    start = (30.0, -5.0, 1.2)
    n = 15
    phi = v * dt * np.arange(n) / R  # left turn at constant speed, in the start frame (x forward, y left)
    local = np.stack([R * np.sin(phi), R * (1 - np.cos(phi))], axis=-1)
    world = frame_to_world(local, start)
    heading = start[2] - phi  # a left (counter-clockwise on screen) turn lowers highway-env's heading
    wps, valid, curv = future_labels(np.column_stack([world, heading]))
    np.testing.assert_allclose(wps[0], local[1:11], atol=1e-5)
    assert valid[0].all() and not valid[-1].any() and valid[n - 3].tolist() == [True, True] + [False] * 8
    kappa_near, kappa_far, yaw_change, length = curv[0]
    assert kappa_near == pytest.approx(1 / R, rel=0.01) and kappa_far == pytest.approx(1 / R, rel=0.01)
    assert yaw_change == pytest.approx(phi[10], rel=1e-5) and length == pytest.approx(2 * v, rel=0.01)
    straight = np.column_stack([np.arange(n) * 1.5, np.zeros(n), np.zeros(n)])
    _, _, curv = future_labels(straight)
    np.testing.assert_allclose(curv[0], [0.0, 0.0, 0.0, 15.0], atol=1e-5)
    standing = np.tile([[3.0, 4.0, 0.5]], (n, 1))
    _, _, curv = future_labels(standing)
    np.testing.assert_allclose(curv[0], 0.0, atol=1e-6)


def test_column_reads_per_frame_fields_without_rasters(tmp_path):
    from d2p_rl.config import load_config
    from d2p_rl.imitation.collect import CollectConfig, collect
    from d2p_rl.imitation.dataset import ExpertDataset

    collect(load_config(CollectConfig, "collect", "smoke"), out=tmp_path)
    ds = ExpertDataset(tmp_path)
    idx = [len(ds) - 1, 0, 3]
    col = ds.column("curvature", idx)
    assert col.shape == (3, 4)
    for j, i in enumerate(idx):
        assert (col[j] == ds[i]["curvature"].numpy()).all()


def _as_follower_version(root, version):
    """Rewrite a dataset's manifest as if collected with another follower version (None: before it was recorded)."""
    import json

    path = root / "manifest.json"
    manifest = json.loads(path.read_text())
    if version is None:
        manifest["versions"].pop("follower")
    else:
        manifest["versions"]["follower"] = version
    path.write_text(json.dumps(manifest))


def test_follower_version_is_recorded_and_datasets_of_two_versions_do_not_mix(dataset_root, tmp_path):
    from d2p_rl.config import ConfigError
    from d2p_rl.envs.controller import FOLLOWER_VERSION

    ds = ExpertDataset(dataset_root)
    assert ds.follower_version == str(FOLLOWER_VERSION)
    old = tmp_path / "old"
    shutil.copytree(dataset_root, old)
    _as_follower_version(old, None)  # manifests from before the version was recorded are version 1
    assert ExpertDataset(old).follower_version == "1"
    assert ConcatExpertDataset([ds, ExpertDataset(dataset_root)]).follower_version == str(FOLLOWER_VERSION)
    with pytest.raises(ValueError, match="follower version 1"):
        ConcatExpertDataset([ds, ExpertDataset(old)])
    cfg = merge_config(CollectConfig, {"episodes": 4, "seed": 2, "scenarios": ["dense_traffic", "unprotected_left"],
                                       "env": {"n_vehicles": 3, "duration": 3.0}, "latency_ms": [200, 400],
                                       "packet_loss": [0.0, 0.5], "pose_noise": [0.0, 0.6], "labels": "future",
                                       "perturb": {"prob": 0.0}}, origin="test")
    with pytest.raises(ConfigError, match="follower version 1"):
        collect(cfg, out=old, resume=True)  # resuming would append episodes driven by another follower
