"""Bad input fails before any work, with exit code 2 and a message naming the field and what is allowed.

Each case below used to pass validation and fail later (after the data collection or the whole training), as a
traceback, or with exit code 0; the run folder must not be made either."""

import json

import pytest
import torch

from d2p_rl.cli import main
from d2p_rl.report import main as report_main


@pytest.fixture
def fake_data(tmp_path):
    """A folder that passes ``--data``'s check (it holds a manifest); nothing may read it before the checks."""
    root = tmp_path / "data"
    root.mkdir()
    (root / "manifest.json").write_text("{}")
    return root


IMITATE_BAD = [
    ("eval_benchmark=nosuch", ["unknown benchmark 'nosuch'", "occlusion"]),
    ("eval_config=nosuch", ["unknown config 'nosuch' for 'evaluate'", "default"]),
    ("model=[nosuch]", ["unknown config 'nosuch' for 'model'", "single"]),
    ("model_overrides=[nosuch=1]", ["unknown key 'nosuch'", "d_model"]),
    ("seed=-1", ["seed=-1 is out of range", "allowed: [0, 4294967295]", "set by the override 'seed=-1'"]),
    ("min_future=11", ["min_future=11 is out of range", "allowed: [0, 10]"]),
    ("val_batches=-1", ["val_batches=-1 is out of range"]),
    ("eval_workers=0", ["eval_workers=0 is out of range"]),
    ("loss.n_clusters=4", ["loss.n_clusters=4 must equal", "n_experts=6"]),
    ("dagger.rounds=1 data=nosuch", ["unknown config 'nosuch' for 'collect'", "default"]),
]


@pytest.mark.parametrize("overrides, expected", IMITATE_BAD, ids=[o for o, _ in IMITATE_BAD])
def test_imitate_rejects_before_any_work(overrides, expected, fake_data, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["imitate", "--config", "smoke", "--data", str(fake_data), "--out", str(out),
                 *overrides.split()]) == 2
    err = capsys.readouterr().err
    assert "config error" in err and "Traceback" not in err
    for text in expected:
        assert text in err
    assert not out.exists()


def test_imitate_dataset_config_checked_before_collecting(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["imitate", "--config", "smoke", "--out", str(out), "data=nosuch"]) == 2
    assert "unknown config 'nosuch' for 'collect'" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_imitate_cuda_without_cuda(fake_data, tmp_path, capsys):
    assert main(["imitate", "--config", "smoke", "--data", str(fake_data), "--out", str(tmp_path / "run"),
                 "device=cuda"]) == 2
    assert "device='cuda' but CUDA is not available" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["imitate", "--config", "smoke"], ["evaluate", "--config", "smoke"],
                                  ["collect", "--config", "smoke"]], ids=["imitate", "evaluate", "collect"])
def test_out_that_is_a_file(argv, fake_data, tmp_path, capsys):
    path = tmp_path / "afile"
    path.write_text("x")
    extra = ["--data", str(fake_data)] if argv[0] == "imitate" else []
    assert main([*argv, *extra, "--out", str(path)]) == 2
    assert f"--out {path} is a file, not a folder" in capsys.readouterr().err


@pytest.mark.parametrize("argv, expected", [
    (["finetune", "--config", "smoke", "seed=-1"], "seed=-1 is out of range"),
    (["finetune", "--config", "smoke", "ppo.seed=-1"], "ppo.seed=-1 is out of range"),
    (["render", "--config", "smoke", "seed=-1"], "seed=-1 is out of range"),
], ids=["finetune", "finetune-ppo", "render"])
def test_negative_seed(argv, expected, capsys):
    assert main(argv) == 2
    assert expected in capsys.readouterr().err


def test_finetune_needs_an_existing_checkpoint(tmp_path, capsys):
    assert main(["finetune", "--config", "smoke", "--out", str(tmp_path / "a")]) == 2
    assert "finetune needs a starting planner: --checkpoint" in capsys.readouterr().err
    out = tmp_path / "b"
    assert main(["finetune", "--config", "smoke", "--checkpoint", str(tmp_path / "nosuch.pt"), "--out", str(out)]) == 2
    assert "checkpoint not found" in capsys.readouterr().err
    assert not out.exists()  # no run folder for a typo


def test_evaluate_checkpoint_that_is_not_a_planner(tmp_path, capsys):
    path = tmp_path / "other.pt"
    torch.save({"foo": 1}, path)
    assert main(["evaluate", "--config", "smoke", "--checkpoint", str(path)]) == 2
    err = capsys.readouterr().err
    assert "checkpoint error" in err and "is not a planner checkpoint (needs 'model' and 'model_config')" in err


@pytest.mark.parametrize("content, expected", [
    (b"# notes, not a checkpoint", "not a file torch.save wrote"),
    (None, "holds a Tensor, not a checkpoint"),
], ids=["text", "tensor"])
def test_checkpoint_that_is_not_a_torch_dict(content, expected, tmp_path, capsys):
    path = tmp_path / "x.pt"
    if content is None:
        torch.save(torch.zeros(2), path)
    else:
        path.write_bytes(content)
    assert main(["evaluate", "--config", "smoke", "--checkpoint", str(path)]) == 2
    assert expected in capsys.readouterr().err


def test_evaluate_policy_and_checkpoint_together(tmp_path, capsys):
    assert main(["evaluate", "--config", "smoke", "--policy", "expert", "--checkpoint", str(tmp_path / "x.pt")]) == 2
    assert "--policy expert and --checkpoint" in capsys.readouterr().err


def test_bench_without_target(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench"])
    assert exc.value.code == 2
    assert "'bench' needs a target; choose one of: env, planner" in capsys.readouterr().err


def test_collect_resume_needs_out(capsys):
    assert main(["collect", "--config", "smoke", "--resume"]) == 2
    assert "--resume continues the collection in --out: give --out" in capsys.readouterr().err


def test_report_rejects_what_is_not_an_evaluation(tmp_path):
    text = tmp_path / "notes.md"
    text.write_text("# not json")
    with pytest.raises(SystemExit, match="is not JSON"):
        report_main([f"a={text}"])
    run = tmp_path / "run"  # an imitate run folder: its summary.json is the training's, its evaluation in eval/
    (run / "eval").mkdir(parents=True)
    (run / "summary.json").write_text(json.dumps({"steps": 3}))
    (run / "eval" / "summary.json").write_text(json.dumps({"ds": 1.0}))
    with pytest.raises(SystemExit, match=r"is not a `d2p-rl evaluate` summary \(no n_routes, ds, rc, is\); its "
                                         r"closing evaluation is .*eval/summary.json"):
        report_main([f"a={run}"])
