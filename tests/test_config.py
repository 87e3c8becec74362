"""Comparing a config with the one a run or dataset recorded, and which config a resumed command loads."""

import warnings
from dataclasses import dataclass, field

import pytest

from d2p_rl.cli import config_source
from d2p_rl.config import config_changes, flatten, run_config, to_yaml, warn_resume_changes


@dataclass
class Inner:
    lr: float = 1e-3
    sizes: tuple[int, ...] = (2, 3)


@dataclass
class Schema:
    steps: int = 10
    name: str = "a"
    inner: Inner = field(default_factory=Inner)


def test_flatten_dots_nested_keys_and_keeps_lists():
    assert flatten({"a": 1, "b": {"c": [1, 2], "d": {"e": None}}}) == {"a": 1, "b.c": [1, 2], "b.d.e": None}


def test_changes_name_each_dotted_key_with_old_and_new_value():
    cfg = Schema(steps=20, inner=Inner(lr=0.1))
    recorded = {"steps": 10, "name": "a", "inner": {"lr": 0.001, "sizes": [2, 3]}}
    assert config_changes(recorded, cfg) == ["inner.lr: 0.001 -> 0.1", "steps: 10 -> 20"]
    assert config_changes(recorded, cfg, free={"steps"}) == ["inner.lr: 0.001 -> 0.1"]
    assert config_changes(recorded, Schema()) == []  # a tuple equals the list a file stores


def test_a_field_missing_from_the_record_counts_as_its_default():
    # a field added to the schema after the run was recorded keeps the old behaviour: its default
    assert config_changes({"steps": 10}, Schema()) == []
    assert config_changes({"steps": 10}, Schema(name="b")) == ["name: 'a' -> 'b'"]
    # a recorded key the schema no longer has is a change too
    assert config_changes({"gone": 1}, Schema()) == ["gone: 1 -> None"]


def test_resume_warns_naming_what_changed_and_is_silent_on_free_keys(tmp_path):
    (tmp_path / "config.yaml").write_text(to_yaml(Schema()))
    recorded = run_config(tmp_path)
    assert recorded == {"steps": 10, "name": "a", "inner": {"lr": 0.001, "sizes": [2, 3]}}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert warn_resume_changes(tmp_path, recorded, Schema(steps=99), free={"steps"}) == []
    with pytest.warns(UserWarning, match=r"differs from the run's.*inner\.lr: 0\.001 -> 0\.5.*may change steps"):
        warn_resume_changes(tmp_path, recorded, Schema(inner=Inner(lr=0.5)), free={"steps"})
    with pytest.raises(ValueError, match="no config.yaml"):
        run_config(tmp_path / "missing")


def test_a_resumed_command_loads_the_runs_own_config_unless_told_another(tmp_path):
    (tmp_path / "config.yaml").write_text(to_yaml(Schema()))
    assert config_source(None, str(tmp_path)) == str(tmp_path / "config.yaml")
    assert config_source("smoke", str(tmp_path)) == "smoke"  # --config wins
    assert config_source(None, None) is None  # no resume: the command's default
    assert config_source(None, True) is None  # collect's --resume is a switch (its manifest holds the config)
    assert config_source(None, str(tmp_path / "no_run")) is None  # the runner says what is missing
