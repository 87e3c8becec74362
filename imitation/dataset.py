"""The expert-demonstration dataset written by ``d2p-rl collect``, and its loader (DESIGN section 5).

On-disk format (``FORMAT_VERSION``)::

    ROOT/
      manifest.json            config, seeds, versions, schema, the completed episodes, throughput
      config.yaml              the resolved CollectConfig
      summary.json             what the last ``collect`` run returned
      metrics.csv              one row per completed episode: channel drawn, frames, mean DS, crashes, timing
      episodes/
        000000/                one directory per completed episode (renamed atomically when complete)
          episode.json         scenario, env seed, channel parameters, per-vehicle route status and DS
          data/                a memory-mapped TensorDict (``TensorDict.load_memmap``), batch size []:
            frames/            batch [N]: one row per vehicle per step, sorted by (vehicle, step)
            routes/            batch [V]: one row per connected vehicle
        .000001.tmp-<pid>/     an episode being written (or left by a killed run): ignored, redone on resume

``frames`` stores only what is new at each step; histories are rebuilt here at load time exactly as
the env builds them (``_perceive(first=True)`` in ``d2p_rl.envs.core``): the ego history repeats the
episode's first frame for ``t - k < 0``, the RSU history holds what was delivered at each step, zeros
before the first step. ``past_poses`` (the vehicle's history poses in its current frame) is computed from the
``pose`` rows of the same history (:func:`d2p_rl.geometry.poses_in_frame`, as the env computes it), so every
dataset has it.

==================  =========  ==========  =========================================================
frames key          dtype      shape       meaning
==================  =========  ==========  =========================================================
bev                 uint8      [C, H, W]   the vehicle's own raster at t (``obs["bev"][-1]``)
rsu_bev             uint8      [Cr, H, W]  the RSU frame delivered at t (``obs["rsu_bev"][-1]``)
rsu_pose            float32    [3]         as observed (with pose noise)
rsu_valid           uint8      [1]         0 / 1
rsu_age             float32    [1]         [s]
target              float32    [2]         [m], ego frame
command             uint8      [3]         one-hot over ``d2p_rl.spaces.COMMANDS``
speed               float32    [1]         [m/s]
pose                float64    [3]         world pose (x, y, heading) at t: the ``past_poses`` observation is
                                           rebuilt from it (relative poses only: odometry); the absolute pose
                                           is privileged, for diagnostics
vehicle             int8       []          index i of ``vehicle_i``
step                int16      []          policy step t
waypoints           float32    [10, 2]     label (``labels: plan``, the default): the expert's plan from the
                                           state at t; (``labels: future``): the vehicle's actual positions
                                           at t+1..t+10 in its frame at t
waypoints_valid     bool       [10]        False where there is no label (plan: the terminal frame;
                                           future: t+k past the vehicle's last step)
curvature           float32    [4]         ``CURVATURE_FEATURES`` of that future path (K-means input)
contrast_gap        float32    []          [m] mean distance between the label plan and the plan of the
                                           collect config's ``contrast`` policy from the same state (0 without
                                           one, and in datasets written before the field: read as zeros)
contrast_waypoints  float32    [10, 2]     the ``contrast`` policy's plan from the same state (zeros without one,
                                           and in datasets written before the field)
contrast_valid      bool       [10]        False where there is no contrast plan (no contrast policy, the
                                           terminal frame, datasets written before the field)
cf_gap              float32    []          [m] mean distance between the label plan and the counterfactual plan
cf_waypoints        float32    [10, 2]     the labelling expert's plan from the same state as if the road users
                                           of the collect config's ``counterfactual`` kind were not there (zeros
                                           without one, and in datasets written before the field)
cf_valid            bool       [10]        False where there is no counterfactual plan
==================  =========  ==========  =========================================================

``routes``: ``status`` uint8 (``d2p_rl.envs.scoring.STATUS`` code of how the route ended), ``ds``, ``rc``,
``is`` float32 (the route's final score), ``offset``, ``length`` int64 (its rows in ``frames``).

Incomplete futures: a sample whose vehicle's route ended (arrival, crash, blockage) or whose episode
was truncated within the next 2 s is *kept*, with ``waypoints_valid`` False for the missing steps; a
missing waypoint repeats the last known position (so an unmasked loss sees "stop there", never a
jump to the origin) and the curvature feature covers the known part only. The loader drops samples with
fewer than ``min_future`` valid waypoints (default 1: only the terminal frame of each route, which has no
future at all); pass ``min_future=10`` for complete futures only, or use the mask in the loss.

Crashes: ``routes.status`` flags each vehicle (``episode.json`` holds the same per vehicle plus a
per-episode ``crashed`` flag). With ``future`` labels the loader by default keeps only vehicles whose route
did not end in a crash (``exclude_status=("crashed",)``): a crash is not a demonstration. With ``plan``
labels every route is kept (``exclude_status=()``): the label is the expert's plan from the state reached,
also the states a DART perturbation drove into, and those before a crash are what the expert would do there.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torch.utils.data import Dataset

from d2p_rl import spaces as S
from d2p_rl.envs.scoring import STATUS
from d2p_rl.geometry import poses_in_frame

FORMAT = "d2p-rl/expert-demonstrations"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
EPISODES_DIR = "episodes"
EPISODE_META = "episode.json"
EPISODE_DATA = "data"
EPISODE_NAME = re.compile(r"^\d{6}$")  # a completed episode; a temporary one starts with "."
MAX_VEHICLES = 4  # route_id = episode * MAX_VEHICLES + vehicle (EnvConfig allows 1..4 vehicles)
# The curvature feature of a future path, in the ego frame at t (yaw counter-clockwise = left positive):
#   kappa_near  [1/m] heading change over waypoints 0..5 divided by the arc length driven (floored at MIN_ARC)
#   kappa_far   [1/m] the same over waypoints 5..10
#   yaw_change  [rad] total heading change over the 2 s
#   length      [m]   arc length driven over the 2 s (separates stopping from driving)
CURVATURE_FEATURES = ("kappa_near", "kappa_far", "yaw_change", "length")
MIN_ARC = 1.0  # [m] floor of the arc length in kappa: a standing vehicle has curvature ~0, not noise / 0
FLOAT_KEYS = ("rsu_pose", "rsu_valid", "rsu_age", "target", "command", "speed")
# frame keys added after FORMAT_VERSION 1, with their dtype and per-frame shape: zeros where a dataset lacks them
OPTIONAL_KEYS = {"contrast_gap": (torch.float32, ()), "contrast_waypoints": (torch.float32, (S.T_FUTURE, 2)),
                 "contrast_valid": (torch.bool, (S.T_FUTURE,)), "cf_gap": (torch.float32, ()),
                 "cf_waypoints": (torch.float32, (S.T_FUTURE, 2)), "cf_valid": (torch.bool, (S.T_FUTURE,))}
LABEL_KEYS = ("waypoints", "waypoints_valid", "curvature", *OPTIONAL_KEYS)


def episode_dir(root: Path, index: int) -> Path:
    """Where completed episode ``index`` lives."""
    return Path(root) / EPISODES_DIR / f"{index:06d}"


def follower_version(manifest: dict) -> str:
    """The waypoint-follower version a dataset was collected with (``envs.controller.FOLLOWER_VERSION``);
    manifests written before it was recorded are version 1."""
    return str(manifest.get("versions", {}).get("follower", "1"))


def load_manifest(root: Path | str) -> dict:
    """The dataset's ``manifest.json`` (written when collection starts, updated after every episode)."""
    path = Path(root) / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: {root} is not a dataset written by 'd2p-rl collect'")
    manifest = json.loads(path.read_text())
    if manifest.get("format") != FORMAT or manifest.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: format {manifest.get('format')!r} v{manifest.get('format_version')} is not "
                         f"{FORMAT!r} v{FORMAT_VERSION}")
    frames = manifest.get("schema", {}).get("frames", {})
    for key, channels, grid in (("bev", S.EGO_CHANNELS, S.EGO_GRID), ("rsu_bev", S.RSU_CHANNELS, S.RSU_GRID)):
        want = [len(channels), *grid.shape]
        if key in frames and list(frames[key][1]) != want:
            raise ValueError(f"{path}: its {key} frames are {frames[key][1]} (channels, H, W); this version draws "
                             f"{want} ({', '.join(channels)}): collect the dataset again")
    return manifest


def discover_episodes(root: Path | str) -> list[tuple[int, Path]]:
    """Completed episodes under ``root``, as sorted ``(index, directory)`` pairs.

    The directories are the source of truth (a run killed between renaming an episode into place and
    updating the manifest loses nothing); temporary ``.NNNNNN.tmp-*`` directories are not listed.
    """
    folder = Path(root) / EPISODES_DIR
    if not folder.is_dir():
        return []
    out = []
    for p in folder.iterdir():
        if p.is_dir() and EPISODE_NAME.match(p.name) and (p / EPISODE_META).is_file() \
                and (p / EPISODE_DATA / "meta.json").is_file():
            out.append((int(p.name), p))
    return sorted(out)


def rebuild_rows(offset: int | np.ndarray, step: int | np.ndarray, T: int = S.T_HIST) -> tuple[np.ndarray, np.ndarray]:
    """Rows of a vehicle's history at ``step`` (oldest first) and which of them lie before step 0: (T,) for
    scalars, (B, T) for arrays of B samples.

    Clamping to the first row reproduces the env's ego history; the mask zeroes the RSU history.
    """
    steps = np.asarray(step)[..., None] - (T - 1) + np.arange(T)  # (..., T)
    return np.asarray(offset)[..., None] + np.maximum(steps, 0), steps < 0


def _wrap_indices(indices: Sequence[int] | np.ndarray, n: int) -> np.ndarray:
    """``indices`` as int64 in [0, n) (negative ones count from the end); IndexError when out of range."""
    idx = np.asarray(indices, dtype=np.int64)
    if len(idx) and not (-n <= idx.min() and idx.max() < n):
        raise IndexError(f"indices out of range for a dataset of {n} samples")
    return idx % max(n, 1)


def _cat(parts: list[np.ndarray]) -> torch.Tensor:
    return torch.from_numpy(np.concatenate(parts).astype(np.int64)) if parts else torch.zeros(0, dtype=torch.int64)


class ExpertDataset(Dataset):
    """Samples of an expert dataset with their histories rebuilt; see the module docstring.

    ``dataset[i]`` is a dict of tensors: the vehicle observation keys of ``d2p_rl.spaces``
    (``bev`` uint8 [T, C, H, W], ``rsu_bev`` uint8 [T, Cr, H, W], the rest float32 of their observation
    shapes), the label ``waypoints`` float32 [10, 2] with ``waypoints_valid`` bool [10], ``curvature``
    float32 [4], and int64 scalars ``scenario`` (index into ``scenario_names``), ``episode``, ``vehicle``,
    ``route_id`` and ``step``. Only small per-frame index arrays are read at construction; rasters are
    read from the memory maps on access (each worker process opens its own maps).
    """

    def __init__(self, root: Path | str, exclude_status: Sequence[str] | None = None, min_future: int = 1,
                 episodes: Sequence[int] | None = None) -> None:
        self.root = Path(root)
        self.manifest = load_manifest(self.root)
        self.follower_version = follower_version(self.manifest)
        self.labels = str(self.manifest.get("config", {}).get("labels", "future"))
        if exclude_status is None:
            exclude_status = () if self.labels == "plan" else ("crashed",)
        for s in exclude_status:
            if s not in STATUS:
                raise ValueError(f"exclude_status: unknown route status {s!r}; choose from: {', '.join(STATUS)}")
        if not 0 <= min_future <= S.T_FUTURE:
            raise ValueError(f"min_future={min_future} is out of range; allowed: [0, {S.T_FUTURE}]")
        self.exclude_status = tuple(exclude_status)
        self.min_future = min_future
        self.scenario_names: list[str] = list(self.manifest["scenario_names"])
        found = discover_episodes(self.root)
        if episodes is not None:
            wanted = set(episodes)
            found = [(i, p) for i, p in found if i in wanted]
        self.episode_indices = [i for i, _ in found]
        self.episode_paths = [p / EPISODE_DATA for _, p in found]
        self.episode_meta = [json.loads((p / EPISODE_META).read_text()) for _, p in found]
        excluded = [STATUS[s] for s in self.exclude_status]
        pos, rows, vehicle, step, offset = [], [], [], [], []
        for k, path in enumerate(self.episode_paths):
            td = TensorDict.load_memmap(path)
            veh = td["frames", "vehicle"].numpy().astype(np.int64)
            keep = td["frames", "waypoints_valid"].numpy().sum(axis=1) >= min_future
            status = td["routes", "status"].numpy()
            keep &= ~np.isin(status[veh], excluded)
            idx = np.nonzero(keep)[0]
            pos.append(np.full(len(idx), k, np.int64))
            rows.append(idx)
            vehicle.append(veh[idx])
            step.append(td["frames", "step"].numpy()[idx].astype(np.int64))
            offset.append(td["routes", "offset"].numpy()[veh[idx]])
        self._pos, self._row, self._vehicle, self._step, self._offset = map(_cat, (pos, rows, vehicle, step, offset))
        ep = torch.tensor(self.episode_indices, dtype=torch.int64)
        self.episode = ep[self._pos] if len(ep) else torch.zeros(0, dtype=torch.int64)
        self.vehicle = self._vehicle
        self.route_ids = self.episode * MAX_VEHICLES + self.vehicle
        scen = torch.tensor([m["scenario_index"] for m in self.episode_meta], dtype=torch.int64)
        self.scenario = scen[self._pos] if len(scen) else torch.zeros(0, dtype=torch.int64)
        self._tds: dict[int, dict[str, torch.Tensor]] = {}
        self._mem: dict[str, torch.Tensor] | None = None  # every frame in RAM (load_frames), maybe shared
        self._ep_start = torch.zeros(0, dtype=torch.int64)  # row of each episode's first frame in _mem
        self._zero_row = 0  # the all-zero row of _mem["rsu_bev"] (RSU history before step 0)

    def load_into_memory(self) -> ExpertDataset:
        """Copy every episode's frames into one in-RAM tensor per key (about 61 kB per frame), so that
        :meth:`batch` gathers a whole batch with one index per key instead of ~15 tensor ops per sample."""
        if self._mem is None and self.episode_paths:
            load_frames([self])
        return self

    def _memory_rows(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Rows of the in-RAM frames for the samples ``idx``: the ego history (B, T) oldest first (clamped
        to the episode's first frame), the RSU history (B, T) (the all-zero row before step 0) and the
        current frame (B,)."""
        start = self._ep_start[self._pos[idx]]  # (B,) first row of each sample's episode
        hist, before = rebuild_rows(self._offset[idx].numpy(), self._step[idx].numpy())  # (B, T) in-episode rows
        hist = start[:, None] + torch.from_numpy(hist)  # (B, T)
        rsu_hist = torch.where(torch.from_numpy(before), self._zero_row, hist)  # (B, T)
        return hist, rsu_hist, start + self._row[idx]

    def batch(self, indices: Sequence[int] | np.ndarray) -> dict[str, torch.Tensor]:
        """``collate([self[i] for i in indices])``, vectorised when the frames are in memory."""
        idx = torch.from_numpy(_wrap_indices(indices, len(self)))
        if self._mem is None:
            return collate([self[int(i)] for i in idx])
        out = gather_frames(self._mem, *self._memory_rows(idx))
        return out | sample_meta(self, idx)

    def __len__(self) -> int:
        return len(self._row)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_tds"] = {}  # memory maps are reopened in each worker
        return state

    def _episode(self, k: int) -> dict[str, torch.Tensor]:
        """Episode ``k``'s frames as plain tensors over the memory maps (opened once per process).

        ``as_subclass`` drops ``MemoryMappedTensor``'s per-index bookkeeping (10x faster indexing); the
        storage stays the mapped file, so only the rows indexed are read.
        """
        frames = self._tds.get(k)
        if frames is None:
            td = TensorDict.load_memmap(self.episode_paths[k])["frames"]
            frames = {key: value.as_subclass(torch.Tensor) for key, value in td.items()}
            for key, (dtype, shape) in OPTIONAL_KEYS.items():
                if key not in frames:
                    frames[key] = torch.zeros((len(frames["step"]), *shape), dtype=dtype)
            self._tds[k] = frames
        return frames

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"index {i} out of range for a dataset of {len(self)} samples")
        k, row = int(self._pos[i]), int(self._row[i])
        frames = self._episode(k)
        hist, before = rebuild_rows(int(self._offset[i]), int(self._step[i]))
        hist_t = torch.from_numpy(hist)
        rsu = frames["rsu_bev"][hist_t]
        rsu[torch.from_numpy(before)] = 0
        item = {"bev": frames["bev"][hist_t], "rsu_bev": rsu,
                "past_poses": past_poses(frames["pose"][hist_t], frames["pose"][row])}
        for key in FLOAT_KEYS:
            item[key] = frames[key][row].clone().to(torch.float32)  # a copy: the maps are writable
        for key in LABEL_KEYS:
            item[key] = frames[key][row].clone()
        item["scenario"] = self.scenario[i].clone()
        item["episode"] = self.episode[i].clone()
        item["vehicle"] = self.vehicle[i].clone()
        item["route_id"] = self.route_ids[i].clone()
        item["step"] = self._step[i].clone()
        return item

    def column(self, key: str, indices: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        """A per-frame field (e.g. ``curvature``) of the given samples (all when None), without reading
        any raster: what K-means fitting and statistics need."""
        idx = np.arange(len(self)) if indices is None else np.asarray(indices, dtype=np.int64)
        pos, row = self._pos.numpy()[idx], self._row.numpy()[idx]
        out = [None] * len(idx)
        for k in np.unique(pos):
            sel = np.nonzero(pos == k)[0]
            values = self._episode(int(k))[key][torch.from_numpy(row[sel])].numpy()
            for j, v in zip(sel, values):
                out[j] = v
        return np.stack(out) if out else np.zeros((0,))

    def routes(self) -> list[dict]:
        """Every route of the loaded episodes (filtered or not): episode, vehicle, route_id, status, ds, rc, is."""
        out = []
        for index, meta in zip(self.episode_indices, self.episode_meta):
            for r in meta["routes"]:
                out.append({"episode": index, "route_id": index * MAX_VEHICLES + r["vehicle"], **r})
        return out


def collate(items: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack a list of :class:`ExpertDataset` items into a dict of batched tensors (for ``DataLoader``)."""
    if not items:
        raise ValueError("collate: empty batch")
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


def split_by_route(dataset: ExpertDataset | ConcatExpertDataset, val_fraction: float,
                   seed: int = 0) -> tuple[list[int], list[int]]:
    """Train / validation sample indices of ``dataset``, split by route (episode, vehicle), not by frame.

    Consecutive frames of one route are nearly identical, so a frame-level split would leak them into
    validation. A seeded permutation of the routes present in ``dataset`` assigns
    ``round(val_fraction * routes)`` of them (at least one when ``val_fraction > 0`` and there are two or
    more routes) to validation.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction={val_fraction!r} is out of range; allowed: [0, 1)")
    if isinstance(dataset, ConcatExpertDataset):  # each part split on its own: a route keeps its side when
        train, val = [], []                       # datasets are added (DAgger rounds)
        for k, part in enumerate(dataset.datasets):
            t, v = split_by_route(part, val_fraction, seed)
            train += [i + int(dataset._starts[k]) for i in t]
            val += [i + int(dataset._starts[k]) for i in v]
        return train, val
    ids = dataset.route_ids.numpy()
    routes = np.unique(ids)
    n_val = int(round(val_fraction * len(routes)))
    if val_fraction > 0 and len(routes) >= 2:
        n_val = min(max(n_val, 1), len(routes) - 1)
    val_routes = np.random.default_rng(seed).permutation(routes)[:n_val]
    is_val = np.isin(ids, val_routes)
    return np.nonzero(~is_val)[0].tolist(), np.nonzero(is_val)[0].tolist()


ROUTE_BLOCK = 10**9  # route ids of the k-th dataset of a ConcatExpertDataset are offset by k * ROUTE_BLOCK


RASTER_KEYS = ("bev", "rsu_bev")  # (C, H, W) uint8 frames, kept channels-last in RAM (:func:`_frame_store`)


def _frame_store(key: str, n: int, like: torch.Tensor) -> torch.Tensor:
    """An empty (n, *like.shape[1:]) store for ``n`` in-RAM frames of ``key``, ``like`` its frames of one episode.
    A raster's (``RASTER_KEYS``) store has the shape (n, C, H, W) but channels-last memory ((n, H, W, C)
    contiguous): a batch gathered from it is laid out as the planner's convs read it
    (``model.encoder.raster_to_float``), so the uint8 -> float conversion of every step is a plain copy instead of a
    transposing one (about 5 % of a training step, results, session 40). The transposition is paid once here, when
    the frames are loaded."""
    if key not in RASTER_KEYS:
        return torch.empty((n, *like.shape[1:]), dtype=like.dtype)
    _, C, H, W = like.shape
    return torch.empty((n, H, W, C), dtype=like.dtype).movedim(-1, 1)  # (n, C, H, W), channels-last strides


def load_frames(datasets: Sequence[ExpertDataset]) -> dict[str, torch.Tensor]:
    """Copy the frames of every episode of ``datasets`` into one in-RAM tensor per key, shared by all of
    them, so that a batch drawn across datasets (expert data and DAgger rounds) is one ``index_select`` per
    key: no per-dataset gather, concatenation and reordering. ``rsu_bev`` has one all-zero row more, the
    RSU history before step 0. Allocated once at its final size (no second copy of the largest tensors)."""
    episodes = [(d, k) for d in datasets for k in range(len(d.episode_paths))]
    frames = [d._episode(k) for d, k in episodes]
    lengths = [len(f["step"]) for f in frames]
    total = sum(lengths)
    common = set.intersection(*(set(f) for f in frames))  # a field some episodes lack (newer code wrote the others)
    mem = {key: _frame_store(key, total + (key == "rsu_bev"), value) for key, value in frames[0].items()
           if key in common}
    mem["rsu_bev"][total] = 0
    starts, row = [], 0
    for f, n in zip(frames, lengths):
        for key in mem:
            mem[key][row:row + n] = f[key]
        starts.append(row)
        row += n
    first = 0
    for d in datasets:
        n_ep = len(d.episode_paths)
        d._mem, d._zero_row = mem, total
        d._ep_start = torch.tensor(starts[first:first + n_ep], dtype=torch.int64)
        d._tds = {}
        first += n_ep
    return mem


def sample_meta(dataset: ExpertDataset | ConcatExpertDataset, idx: torch.Tensor) -> dict[str, torch.Tensor]:
    """The per-sample index columns of a batch (scenario, episode, vehicle, route id, step) for ``idx`` (B,)."""
    return {"scenario": dataset.scenario[idx], "episode": dataset.episode[idx], "vehicle": dataset.vehicle[idx],
            "route_id": dataset.route_ids[idx], "step": dataset._step[idx]}


def past_poses(history: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
    """The ``past_poses`` observation (..., T, 3) float32 from the world ``pose`` rows of a history (..., T, 3) and
    of the current frame (..., 3): what the env returns for the same poses, bit for bit."""
    return torch.from_numpy(poses_in_frame(history.numpy(), current.numpy()).astype(np.float32))


def gather_frames(mem: dict[str, torch.Tensor], hist: torch.Tensor, rsu_hist: torch.Tensor,
                  rows: torch.Tensor) -> dict[str, torch.Tensor]:
    """The observation and label tensors of a batch from in-RAM frames (:func:`load_frames`): ``hist`` /
    ``rsu_hist`` (B, T) rows of the ego / RSU histories, ``rows`` (B,) the current frames.
    ``index_select`` on flat rows is about twice as fast as advanced indexing of the rasters here."""
    B, T = hist.shape
    out = {}
    for key, h in {"bev": hist, "rsu_bev": rsu_hist}.items():
        rows_hwc = mem[key].movedim(1, -1)  # (N, H, W, C), contiguous in RAM (:func:`_frame_store`)
        picked = rows_hwc.index_select(0, h.reshape(-1)).view(B, T, *rows_hwc.shape[1:])  # (B, T, H, W, C)
        out[key] = picked.movedim(-1, 2)  # (B, T, C, H, W), channels-last in memory
    poses = mem["pose"].index_select(0, hist.reshape(-1)).view(B, T, 3)  # (B, T, 3) world
    out["past_poses"] = past_poses(poses, mem["pose"].index_select(0, rows))  # (B, T, 3)
    for key in FLOAT_KEYS:
        out[key] = mem[key].index_select(0, rows).to(torch.float32)
    for key in LABEL_KEYS:
        out[key] = mem[key].index_select(0, rows)
    return out


class ConcatExpertDataset(Dataset):
    """Several expert datasets as one (e.g. the expert's and DAgger rounds'), with the interface of
    :class:`ExpertDataset` that training uses: ``route_ids`` (offset per dataset so routes stay distinct),
    ``scenario``, ``scenario_names``, ``column`` and items whose ``route_id`` carries the offset."""

    def __init__(self, datasets: Sequence[ExpertDataset]) -> None:
        if not datasets:
            raise ValueError("ConcatExpertDataset needs at least one dataset")
        names = datasets[0].scenario_names
        for d in datasets[1:]:
            if d.scenario_names != names:
                raise ValueError(f"{d.root}: scenario names {d.scenario_names} differ from {datasets[0].root}: {names}")
            if d.follower_version != datasets[0].follower_version:
                raise ValueError(f"{d.root} was collected with follower version {d.follower_version}, "
                                 f"{datasets[0].root} with {datasets[0].follower_version}: the same plans drive "
                                 "differently under the two, so their samples do not mix (collect again)")
        self.datasets = list(datasets)
        self.scenario_names = list(names)
        self.manifest = datasets[0].manifest
        self.follower_version = datasets[0].follower_version
        self._starts = np.cumsum([0] + [len(d) for d in datasets])
        self.route_ids = torch.cat([d.route_ids + k * ROUTE_BLOCK for k, d in enumerate(datasets)])
        self.scenario = torch.cat([d.scenario for d in datasets])
        self.episode = torch.cat([d.episode for d in datasets])
        self.vehicle = torch.cat([d.vehicle for d in datasets])
        self._step = torch.cat([d._step for d in datasets])

    def __len__(self) -> int:
        return int(self._starts[-1])

    @property
    def starts(self) -> np.ndarray:
        """(n_parts + 1,) index of each part's first sample in the concatenation, then the total length."""
        return self._starts

    def load_into_memory(self) -> ConcatExpertDataset:
        """Every part's frames in one shared in-RAM store (:func:`load_frames`)."""
        parts = [d for d in self.datasets if d.episode_paths]
        if parts and not self._shared_memory():
            load_frames(parts)
        return self

    def _shared_memory(self) -> bool:
        mems = [d._mem for d in self.datasets if d.episode_paths]
        return bool(mems) and mems[0] is not None and all(m is mems[0] for m in mems)

    def batch(self, indices: Sequence[int] | np.ndarray) -> dict[str, torch.Tensor]:
        """``collate([self[i] for i in indices])``: one gather from the shared in-RAM frames
        (:meth:`load_into_memory`), else each part gathers its samples, then the original order."""
        idx = _wrap_indices(indices, len(self))
        which = np.searchsorted(self._starts, idx, side="right") - 1
        if self._shared_memory():
            B, T = len(idx), S.T_HIST
            hist, rsu_hist = torch.empty((B, T), dtype=torch.int64), torch.empty((B, T), dtype=torch.int64)
            rows = torch.empty(B, dtype=torch.int64)
            for k in np.unique(which):
                sel = torch.from_numpy(np.nonzero(which == k)[0])
                local = torch.from_numpy(idx[sel.numpy()] - self._starts[k])
                hist[sel], rsu_hist[sel], rows[sel] = self.datasets[int(k)]._memory_rows(local)
            mem = next(d._mem for d in self.datasets if d.episode_paths)
            out = gather_frames(mem, hist, rsu_hist, rows)
            return out | sample_meta(self, torch.from_numpy(idx))
        order, parts = [], []
        for k in np.unique(which):
            sel = np.nonzero(which == k)[0]
            part = self.datasets[int(k)].batch(idx[sel] - self._starts[k])
            part["route_id"] = part["route_id"] + int(k) * ROUTE_BLOCK
            order.append(sel)
            parts.append(part)
        inverse = torch.from_numpy(np.argsort(np.concatenate(order), kind="stable"))
        return {key: torch.cat([p[key] for p in parts])[inverse] for key in parts[0]}

    def _locate(self, i: int) -> tuple[int, int]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"index {i} out of range for a dataset of {len(self)} samples")
        i %= len(self)
        k = int(np.searchsorted(self._starts, i, side="right") - 1)
        return k, i - int(self._starts[k])

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        k, j = self._locate(int(i))
        item = self.datasets[k][j]
        item["route_id"] = item["route_id"] + k * ROUTE_BLOCK
        return item

    def column(self, key: str, indices: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        idx = np.arange(len(self)) if indices is None else np.asarray(indices, dtype=np.int64)
        which = np.searchsorted(self._starts, idx, side="right") - 1
        parts: list[np.ndarray | None] = [None] * len(idx)
        for k in np.unique(which):
            sel = np.nonzero(which == k)[0]
            values = self.datasets[int(k)].column(key, idx[sel] - self._starts[k])
            for j, v in zip(sel, values):
                parts[j] = v
        return np.stack(parts) if parts else np.zeros((0,))
