"""The package as a user installs it: a wheel that carries the model configs, defaults that
resolve to the working directory (never the install location), the `dap-pose` name, and a
lock file that pins every dependency with a hash."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ("paper", "small", "tiny", "tiny-nodta")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    # --no-build-isolation: the build backend (setuptools, wheel) comes from the locked venv.
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
                    "--wheel-dir", str(out), str(ROOT)], check=True, cwd=out)
    found = sorted(out.glob("*.whl"))
    assert len(found) == 1, found
    return found[0]


def test_the_wheel_is_dap_pose_and_carries_the_configs(wheel: Path) -> None:
    assert wheel.name.startswith("dap_pose-"), wheel.name
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
        metadata = next(n for n in names if n.endswith(".dist-info/METADATA"))
        assert re.search(r"^Name: dap-pose$", archive.read(metadata).decode(), re.M)
    for name in CONFIGS:
        assert f"dap/configs/{name}.json" in names, name
    assert "dap/configs/ablations/tiny-cosine.json" in names
    # Weights and experiment manifests are not configs: they stay out of the package.
    assert not [n for n in names if n.endswith(".safetensors") or "experiments/" in n]


def test_an_installed_wheel_reads_its_configs_and_writes_to_the_working_directory(wheel: Path,
                                                                                   tmp_path: Path) -> None:
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as archive:
        archive.extractall(site)
    work = tmp_path / "work"
    work.mkdir()
    probe = (
        "import json, dap, dap.config as c, dap.train as t\n"
        "cfg = c.load_config('tiny')\n"
        "print(json.dumps({'package': dap.__file__, 'models': str(c.models_dir()), 'name': cfg['name'],\n"
        "                  'runs': str(t.runs_root().resolve()), 'data': str(t.data_root().resolve())}))\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("DAP_RUNS_DIR", "DAP_DATA_DIR")}
    env["PYTHONPATH"] = str(site)  # ahead of the checkout's editable install
    run = subprocess.run([sys.executable, "-c", probe], cwd=work, env=env, capture_output=True, text=True,
                         check=True)
    import json
    got = json.loads(run.stdout)
    assert Path(got["package"]).is_relative_to(site), got
    assert Path(got["models"]).is_relative_to(site) and got["name"] == "tiny", got
    assert got["runs"] == str(work.resolve() / "runs") and got["data"] == str(work.resolve() / "data"), got
    env.update(DAP_RUNS_DIR=str(tmp_path / "elsewhere" / "runs"), DAP_DATA_DIR=str(tmp_path / "elsewhere" / "d"))
    got = json.loads(subprocess.run([sys.executable, "-c", probe], cwd=work, env=env, capture_output=True,
                                    text=True, check=True).stdout)
    assert got["runs"] == str(tmp_path / "elsewhere" / "runs") and got["data"] == str(tmp_path / "elsewhere" / "d")


def test_the_lock_pins_every_package_with_a_hash() -> None:
    lines = [line for line in (ROOT / "requirements.lock").read_text(encoding="utf-8").splitlines()
             if line and not line.startswith("#")]
    pins = {}
    for line in lines:
        found = re.fullmatch(r"([a-z0-9][a-z0-9._-]*)==(\S+) --hash=sha256:([0-9a-f]{64})", line)
        assert found, line
        pins[found.group(1)] = found.group(2)
    # Every direct dependency of pyproject.toml (and the test extra) is in the lock.
    text = (ROOT / "pyproject.toml").read_text(encoding="utf-8")
    direct = re.findall(r'"([A-Za-z0-9_.-]+)(?:\[[^\]]*\])?\s*[<>=!~]', text)
    missing = [name for name in direct if name.lower().replace("_", "-") not in pins]
    assert not missing, missing
    assert "torch" in pins and "maturin" in pins
    header = (ROOT / "requirements.lock").read_text(encoding="utf-8").splitlines()[1]
    assert header.startswith("# interpreter: cpython3."), header
