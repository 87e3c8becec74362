"""The wheel holds every sub-package and the configs (DESIGN section 2): build it, import from it."""

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest


@pytest.mark.slow
def test_wheel_contains_and_imports_every_module(tmp_path, repo_root):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(tmp_path), str(repo_root)], check=True)
    wheel = next(tmp_path.glob("d2p_rl-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    sources = [p for pkg, folder in (("d2p_rl", "d2p_rl"), ("d2p_rl/envs", "envs"))
               for p in (repo_root / folder).glob("*.py")]
    for pkg, folder in (("d2p_rl", "d2p_rl"), ("d2p_rl/envs", "envs"), ("d2p_rl/model", "d2p_rl/model"),
                        ("d2p_rl/imitation", "imitation"), ("d2p_rl/finetune", "finetune")):
        for src in (repo_root / folder).glob("*.py"):
            assert f"{pkg}/{src.name}" in names, src
    assert sources
    for yaml in (repo_root / "configs").rglob("*.yaml"):
        assert f"d2p_rl/configs/{yaml.relative_to(repo_root / 'configs')}" in names, yaml
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    modules = [n[:-3].replace("/", ".") for n in names if n.endswith(".py") and not n.endswith("__main__.py")]
    code = ("import importlib, sys; sys.path.insert(0, sys.argv[1]); "
            "[importlib.import_module(m) for m in sys.argv[2:]]; "
            "import d2p_rl.config as c; assert c.config_root().as_posix().startswith(sys.argv[1]), c.config_root(); "
            "assert 'smoke' in c.available_configs('render')")
    subprocess.run([sys.executable, "-c", code, str(site), *modules], check=True, cwd=tmp_path)
    assert Path(site / "d2p_rl" / "envs" / "core.py").is_file()
