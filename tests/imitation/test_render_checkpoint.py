"""`d2p-rl render --checkpoint`: the rendered episode is the one the planner drives in `evaluate`."""

import json

from d2p_rl.cli import main
from d2p_rl.config import load_config
from d2p_rl.envs.core import V2XParallelEnv
from d2p_rl.envs.render import RenderConfig
from d2p_rl.imitation.policy import CheckpointPolicyFactory


def test_render_drives_the_checkpoint_as_evaluate_does(tmp_path, tiny_checkpoint):
    out = tmp_path / "r"
    assert main(["render", "--config", "smoke", "--checkpoint", str(tiny_checkpoint), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["policy"] == f"checkpoint {tiny_checkpoint}" and (out / "episode.gif").is_file()
    # the same episode stepped by hand with the planner policy (plan fusion as configured) scores the same
    cfg = load_config(RenderConfig, "render", "smoke")
    env = V2XParallelEnv(cfg.env, cfg.channel)
    policy = CheckpointPolicyFactory(tiny_checkpoint, cfg.ensemble)()
    obs, _ = env.reset(seed=cfg.seed)
    policy.reset(env)
    for _ in range(cfg.max_steps):
        if not env.agents:
            break
        obs, *_ = env.step(policy.act(env, obs))
    expected = {a: v.score.rc for a, v in env.vehicles.items()}
    assert {a: r["rc"] for a, r in summary["routes"].items()} == expected
    # and not the scripted route follower the smoke config names
    assert main(["render", "--config", "smoke", "--out", str(tmp_path / "route")]) == 0
    route = json.loads((tmp_path / "route" / "summary.json").read_text())
    assert route["policy"] == "route"


def test_render_with_a_missing_checkpoint_fails_naming_it(tmp_path, capsys):
    assert main(["render", "--config", "smoke", "--checkpoint", str(tmp_path / "none.pt")]) == 2
    assert "none.pt" in capsys.readouterr().err
