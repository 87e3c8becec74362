"""Top-down rendering of the V2X intersection and ``d2p-rl render`` (DESIGN section 3).

The scene is drawn in highway-env's screen convention (world +y points down the image), with the
corner buildings, every vehicle and VRU, each connected vehicle's planned waypoints, the RSU's coverage,
and the area hidden from ``vehicle_0`` shaded. With ``rasters: true`` the chosen vehicle's current ego
raster and the RSU raster it received are drawn beside it. ``trace.csv`` beside the video holds the state of
every connected vehicle at every step (pose, speed, plan length, RSU message, route status), so that two
renders of one episode (e.g. with the RSU cut, ``channel.packet_loss=1.0``) can be compared step by step.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw
from tqdm import tqdm

from d2p_rl import spaces as S
from d2p_rl.config import check_choice, check_out_dir, check_range, to_yaml
from d2p_rl.envs.config import ChannelConfig, EnvConfig
from d2p_rl.envs.core import RSU_POSE, V2XParallelEnv
from d2p_rl.envs.policies import POLICIES
from d2p_rl.envs.world import EgoVehicle, VulnerableRoadUser, pose_of
from d2p_rl.geometry import RasterGrid, frame_to_world, world_to_frame
from d2p_rl.imitation.ensemble import EnsembleConfig

COLORS = {
    "background": (46, 52, 46), "road": (96, 96, 96), "line": (220, 220, 220), "building": (140, 100, 70),
    "ego": (50, 120, 230), "car": (210, 210, 210), "pedestrian": (230, 60, 60), "cyclist": (245, 160, 40),
    "plan": (90, 240, 120), "rsu": (250, 230, 60), "crashed": (120, 30, 30),
}


@dataclass
class RenderConfig:
    """``d2p-rl render``: one episode with a scripted policy (or a planner checkpoint, ``--checkpoint``),
    written as a GIF or MP4."""

    env: EnvConfig = field(default_factory=EnvConfig)
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    policy: str = "route"  # a name in d2p_rl.envs.POLICIES (ignored with --checkpoint)
    # plan fusion of a checkpoint's planner (--checkpoint only), as `evaluate` drives it by default
    ensemble: EnsembleConfig = field(default_factory=EnsembleConfig)
    seed: int = 0
    max_steps: int = 0  # stop after this many steps (0 = until the episode ends)
    format: str = "gif"  # "gif" or "mp4" (mp4 needs imageio-ffmpeg)
    rasters: bool = False  # draw the agent's ego raster and received RSU raster beside the scene
    agent: str = "vehicle_0"  # whose rasters and occlusion are shown
    view_radius: float = 55.0  # [m] half side of the top-down window around the intersection
    scale: float = 5.0  # [px/m]
    fps: int = 5  # [frames/s] of the output (5 = real time)

    def __post_init__(self) -> None:
        check_choice("policy", self.policy, list(POLICIES))
        check_choice("format", self.format, ["gif", "mp4"])
        check_range("max_steps", self.max_steps, 0)
        check_range("seed", self.seed, 0)
        check_range("view_radius", self.view_radius, 5.0)
        check_range("scale", self.scale, 0.5, 20.0)
        check_range("fps", self.fps, 1)
        agents = [f"vehicle_{i}" for i in range(self.env.n_vehicles)]
        check_choice("agent", self.agent, agents)


def _box(position: np.ndarray, heading: float, length: float, width: float) -> np.ndarray:
    c, s = np.cos(heading), np.sin(heading)
    corners = np.array([[length / 2, width / 2], [length / 2, -width / 2], [-length / 2, -width / 2],
                        [-length / 2, width / 2]])
    return position + corners @ np.array([[c, s], [-s, c]])


def draw_scene(env: V2XParallelEnv, agent: str = "vehicle_0", view_radius: float = 55.0,
               scale: float = 5.0) -> np.ndarray:
    """RGB uint8 (H, W, 3) top-down frame of the current state of ``env``."""
    size = int(2 * view_radius * scale)
    img = Image.new("RGB", (size, size), COLORS["background"])
    draw = ImageDraw.Draw(img, "RGBA")

    def px(p: np.ndarray) -> list[tuple[float, float]]:
        p = np.atleast_2d(p)
        return [((x + view_radius) * scale, (y + view_radius) * scale) for x, y in p]

    sm = env.static_map
    for lane, width in zip(sm.lanes, sm.lane_widths):
        draw.line(px(lane), fill=COLORS["road"], width=max(1, int(width * scale)))
    for line in sm.lane_lines:
        draw.line(px(line), fill=COLORS["line"], width=1)
    for b in sm.buildings:
        draw.polygon(px(b), fill=COLORS["building"])
    lo, hi = S.RSU_GRID.x_min, S.RSU_GRID.x_max
    corners = frame_to_world(np.array([[hi, hi], [hi, lo], [lo, lo], [lo, hi]]), RSU_POSE)
    draw.polygon(px(corners), outline=COLORS["rsu"] + (255,), fill=COLORS["rsu"] + (18,))
    r = 1.2 * scale
    cx, cy = px(np.array(RSU_POSE[:2]))[0]
    draw.ellipse([cx - r, cy - r, cx + r, cy + r], fill=COLORS["rsu"])

    shade = _hidden_mask(env, agent, view_radius, scale, size)
    if shade is not None:
        overlay = np.zeros((size, size, 4), np.uint8)
        overlay[shade] = (0, 0, 0, 110)
        img.paste(Image.fromarray(overlay, "RGBA"), (0, 0), Image.fromarray(overlay, "RGBA"))
        draw = ImageDraw.Draw(img, "RGBA")

    for o in env.world.road.vehicles:
        if isinstance(o, VulnerableRoadUser):
            color = COLORS[o.KIND]
        elif isinstance(o, EgoVehicle):
            color = COLORS["ego"]
        else:
            color = COLORS["car"]
        if o.crashed:
            color = COLORS["crashed"]
        draw.polygon(px(_box(o.position, o.heading, o.LENGTH, o.WIDTH)), fill=color)
    for a, v in env.vehicles.items():
        path = v.follower._world_path
        if a in env.agents and path is not None:
            for q in px(path[1:]):
                draw.ellipse([q[0] - 2, q[1] - 2, q[0] + 2, q[1] + 2], fill=COLORS["plan"])
    return np.asarray(img)


def _hidden_mask(env: V2XParallelEnv, agent: str, view_radius: float, scale: float,
                 size: int) -> np.ndarray | None:
    """Screen pixels inside ``agent``'s raster window that it cannot see."""
    if agent not in env.agents or agent not in env.vehicles:
        return None
    v = env.vehicles[agent]
    visible = v.history[-1][S.EGO_CHANNELS.index("visibility")] > 0  # (H, W)
    grid: RasterGrid = S.EGO_GRID
    u = (np.arange(size) + 0.5) / scale - view_radius
    wx, wy = np.meshgrid(u, u, indexing="xy")  # image rows follow world y
    local = world_to_frame(np.stack([wx, wy], axis=-1), pose_of(v.ego))
    rc = np.floor(grid.to_pixel(local) + 0.5).astype(int)
    inside = (rc[..., 0] >= 0) & (rc[..., 0] < grid.height) & (rc[..., 1] >= 0) & (rc[..., 1] < grid.width)
    hidden = np.zeros((size, size), bool)
    hidden[inside] = ~visible[rc[..., 0][inside], rc[..., 1][inside]]
    return hidden


def raster_panel(frame: np.ndarray, channels: tuple[str, ...], size: int) -> np.ndarray:
    """A colour composite (size, size, 3) of one uint8 raster (C, H, W)."""
    def layer(name: str) -> np.ndarray:
        return frame[channels.index(name)] > 127 if name in channels else np.zeros(frame.shape[1:], bool)

    rgb = np.zeros((*frame.shape[1:], 3), np.uint8)
    rgb[layer("drivable")] = COLORS["road"]
    rgb[layer("route")] = (40, 110, 60)
    rgb[layer("intents")] = (150, 110, 40)
    rgb[layer("lane_lines")] = COLORS["line"]
    rgb[layer("vehicles")] = COLORS["ego"]
    rgb[layer("vrus")] = COLORS["pedestrian"]
    if "visibility" in channels:
        rgb[~layer("visibility")] //= 3
    return np.asarray(Image.fromarray(rgb).resize((size, size), Image.NEAREST))


def compose(env: V2XParallelEnv, cfg: RenderConfig, obs: dict) -> np.ndarray:
    scene = draw_scene(env, cfg.agent, cfg.view_radius, cfg.scale)
    if not cfg.rasters:
        return scene
    h = scene.shape[0]
    panel = np.zeros((h, h // 2, 3), np.uint8)
    if cfg.agent in obs:
        o = obs[cfg.agent]
        panel[: h // 2] = raster_panel(o["bev"][-1], S.EGO_CHANNELS, h // 2)
        panel[h // 2: 2 * (h // 2)] = raster_panel(o["rsu_bev"][-1], S.RSU_CHANNELS, h // 2)
    return np.concatenate([scene, panel], axis=1)


def write_video(frames: list[np.ndarray], path: Path, fps: int) -> Path:
    """GIF through Pillow, MP4 through imageio-ffmpeg."""
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gif":
        imageio.mimsave(path, frames, duration=1.0 / fps, loop=0)
    else:
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise RuntimeError("format=mp4 needs imageio-ffmpeg: pip install 'd2p-rl[video]'") from None
        imageio.mimsave(path, frames, fps=fps, macro_block_size=1)
    return path


TRACE_FIELDS = ("step", "time_s", "agent", "x", "y", "heading", "speed", "plan_length", "rsu_valid", "rsu_age",
                "status", "infractions")


def trace_rows(env: V2XParallelEnv, obs: dict, step: int) -> list[dict]:
    """One row per connected vehicle still in the episode at ``step``: world pose [m, rad], speed [m/s], the
    length of its last plan [m] (NaN before the first), whether the RSU message in its observation is new
    and how old it is [s], and its route's status and infractions so far."""
    rows = []
    for a, v in env.vehicles.items():
        if a not in obs:
            continue  # its route ended on an earlier step
        # [m] along the waypoints from the vehicle (the frame's origin)
        length = float("nan") if v.plan is None else float(np.linalg.norm(np.diff(v.plan, axis=0, prepend=0.0),
                                                                           axis=1).sum())
        x, y, heading = pose_of(v.ego)
        rows.append({"step": step, "time_s": round(step * S.POLICY_DT, 6), "agent": a, "x": x, "y": y,
                     "heading": heading, "speed": float(v.ego.speed), "plan_length": length,
                     "rsu_valid": int(obs[a]["rsu_valid"][0] > 0), "rsu_age": float(obs[a]["rsu_age"][0]),
                     "status": v.score.status, "infractions": ";".join(v.score.infractions)})
    return rows


def render_episode(cfg: RenderConfig, out: Path | None = None, checkpoint: Path | str | None = None) -> dict:
    """Run one episode of ``cfg.policy``, or of the planner in ``checkpoint`` driving every vehicle with its
    plans fused as ``cfg.ensemble`` says (as ``d2p-rl evaluate --checkpoint`` drives it), and write
    ``episode.<format>``, ``trace.csv`` (:func:`trace_rows`), ``config.yaml`` and ``summary.json`` to ``out``."""
    check_out_dir(out)
    if checkpoint is not None:
        from d2p_rl.imitation.policy import CheckpointPolicyFactory, drawn_for  # torch only when a planner drives

        factory, driver = CheckpointPolicyFactory(checkpoint, cfg.ensemble), f"checkpoint {checkpoint}"
        cfg = replace(cfg, env=drawn_for(cfg.env, factory.observation, f"render: {checkpoint}"))
    else:
        factory, driver = POLICIES[cfg.policy], cfg.policy
    out = Path(out) if out is not None else Path("runs/render")
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yaml").write_text(to_yaml(cfg))
    env = V2XParallelEnv(cfg.env, cfg.channel)
    policy = factory()
    obs, _ = env.reset(seed=cfg.seed)
    policy.reset(env)
    frames = [compose(env, cfg, obs)]
    limit = cfg.max_steps or int(round(cfg.env.duration / S.POLICY_DT))
    # the trace is written as the episode runs (one flush per step): a killed render keeps the steps it ran
    with open(out / "trace.csv", "w", newline="") as f, tqdm(total=limit, desc="render", unit="step") as bar:
        trace = csv.DictWriter(f, fieldnames=TRACE_FIELDS)
        trace.writeheader()
        trace.writerows(trace_rows(env, obs, 0))
        for step in range(1, limit + 1):
            if not env.agents:
                break
            obs, _, _, _, _ = env.step(policy.act(env, obs))
            frames.append(compose(env, cfg, obs))
            trace.writerows(trace_rows(env, obs, step))
            f.flush()
            bar.update()
    path = write_video(frames, out / f"episode.{cfg.format}", cfg.fps)
    summary = {"path": str(path), "trace": str(out / "trace.csv"), "frames": len(frames),
               "scenario": env.scenario.name, "policy": driver,
               "routes": {a: {"ds": v.score.ds, "rc": v.score.rc, "is": v.score.infraction_score,
                              "status": v.score.status} for a, v in env.vehicles.items()}}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"wrote {path} ({len(frames)} frames)")
    return summary
