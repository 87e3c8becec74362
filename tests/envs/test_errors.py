"""Bad config and bad actions fail with messages naming the field or agent."""

import numpy as np
import pytest

from d2p_rl import spaces as S
from d2p_rl.config import ConfigError, merge_config
from d2p_rl.envs import parallel_env
from d2p_rl.envs.render import RenderConfig


def test_unknown_env_key_names_it_and_lists_allowed():
    with pytest.raises(ConfigError, match=r"n_vehicle.*allowed keys.*n_vehicles"):
        parallel_env(n_vehicle=3)


def test_wrong_type_names_the_key():
    with pytest.raises(ConfigError, match="n_vehicles"):
        parallel_env(n_vehicles="three")


def test_value_checks_name_field_and_allowed_values():
    with pytest.raises(ConfigError, match=r"env.n_vehicles=5.*\[1, 4\]"):
        parallel_env(n_vehicles=5)
    with pytest.raises(ConfigError, match=r"latency_ms=300.*0, 200, 400"):
        parallel_env(channel={"latency_ms": 300})
    with pytest.raises(ConfigError, match=r"env.scenario='nowhere'.*occluded_crossing"):
        parallel_env(scenario="nowhere")
    with pytest.raises(ConfigError, match=r"packet_loss"):
        parallel_env(channel={"packet_loss": 1.5})


def test_cli_style_overrides_are_checked():
    cfg = merge_config(RenderConfig, {}, ["env.n_vehicles=2", "channel.latency_ms=400"])
    assert cfg.env.n_vehicles == 2 and cfg.channel.latency_ms == 400
    with pytest.raises(ConfigError, match=r"env.n_vehicels.*allowed keys"):
        merge_config(RenderConfig, {}, ["env.n_vehicels=2"])
    with pytest.raises(ConfigError, match="key=value"):
        merge_config(RenderConfig, {}, ["env.n_vehicles"])
    with pytest.raises(ConfigError, match=r"policy='expertx'.*route"):
        merge_config(RenderConfig, {}, ["policy=expertx"])


@pytest.mark.parametrize("bad,match", [
    (np.full((S.T_FUTURE, 2), np.nan), "NaN"),
    (np.full((S.T_FUTURE, 2), np.inf), "inf"),
    (np.zeros((5, 2)), r"shape \(5, 2\)"),
    (np.full((S.T_FUTURE, 2), 100.0), "beyond"),
    ("fast", "not numeric"),
    (None, "missing action"),
])
def test_bad_vehicle_action_names_the_agent(bad, match):
    env = parallel_env(n_vehicles=2)
    env.reset(seed=0)
    actions = {"vehicle_0": np.zeros((S.T_FUTURE, 2)), "vehicle_1": bad}
    if bad is None:
        del actions["vehicle_1"]
    with pytest.raises(ValueError, match=rf"vehicle_1.*{match}|{match}.*vehicle_1"):
        env.step(actions)


def test_bad_rsu_action():
    env = parallel_env(n_vehicles=1)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="rsu_0"):
        env.step({"vehicle_0": np.zeros((S.T_FUTURE, 2)), "rsu_0": np.full((8, 8), 2.0)})


def test_empty_override_is_an_empty_string():
    from d2p_rl.imitation.train import ImitateConfig

    assert merge_config(ImitateConfig, {}, ["eval_benchmark="]).eval_benchmark == ""
    with pytest.raises(ConfigError, match="epochs"):
        merge_config(ImitateConfig, {}, ["epochs="])
