"""The package works installed like a library: a wheel built from the checkout, installed
into a fresh venv and run from outside the checkout, holds every file it needs at run time
(the Panda MJCF assets), its console commands run, and runs record its version.

The venv sees the current environment's site-packages (jax, mujoco, jsbsim... come from
there; nothing is downloaded), where this checkout's editable install also lives: the
test checks that the wheel's copy, not the checkout, is what gets imported."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# What the build reads from the checkout; the rest (tests, runs, build/ left by earlier
# builds, whose stale files would go into the wheel) stays behind.
SOURCES = ("pyproject.toml", "README.md", "msr_jax", "envs")
NO_COPY = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")

pytestmark = pytest.mark.slow


def _run(cmd, *, cwd, env, timeout=600) -> subprocess.CompletedProcess:
    p = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, f"{' '.join(map(str, cmd))} exited {p.returncode}\n{p.stdout[-3000:]}\n{p.stderr[-6000:]}"
    return p


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(the venv's bin dir, a work dir outside the checkout, the environment to run in)."""
    tmp = tmp_path_factory.mktemp("wheel")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    src = tmp / "src"
    src.mkdir()
    for name in SOURCES:
        (shutil.copytree(ROOT / name, src / name, ignore=NO_COPY) if (ROOT / name).is_dir()
         else shutil.copy2(ROOT / name, src / name))
    wheels = tmp / "wheels"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-cache-dir", "-q",
          "-w", wheels, src], cwd=tmp, env=env)
    (wheel,) = wheels.glob("msr_jax-*.whl")
    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip", venv], cwd=tmp, env=env)
    bin_dir = venv / ("Scripts" if os.name == "nt" else "bin")
    # The environment's pip, run by the venv's interpreter, installs into the venv.
    _run([bin_dir / "python", "-m", "pip", "install", "--no-deps", "--force-reinstall", "--no-cache-dir", "-q",
          wheel], cwd=tmp, env=env)
    work = tmp / "work"
    work.mkdir()
    env["PATH"] = f"{bin_dir}{os.pathsep}{env.get('PATH', '')}"
    return bin_dir, work, env


def _python(installed, code: str, timeout=600) -> str:
    bin_dir, work, env = installed
    return _run([bin_dir / "python", "-c", code], cwd=work, env=env, timeout=timeout).stdout


def test_the_wheel_not_the_checkout_is_imported(installed):
    bin_dir, _, _ = installed
    out = json.loads(_python(installed, "import json, envs, msr_jax, msr_jax.cli; "
                                        "print(json.dumps([envs.__file__, msr_jax.__file__, msr_jax.cli.__file__]))"))
    venv = bin_dir.parent.resolve()
    for path in map(Path, out):
        assert path.resolve().is_relative_to(venv) and not path.resolve().is_relative_to(ROOT), path


def test_the_library_face_and_its_version(installed):
    out = _python(installed, "from importlib.metadata import version; from msr_jax import msr_loss, __version__; "
                             "assert callable(msr_loss); assert __version__ == version('msr-jax'), __version__; "
                             "print(__version__)")
    assert out.strip() and out.strip()[0].isdigit()


def test_panda_steps_from_its_packaged_assets(installed):
    bin_dir, _, _ = installed
    out = _python(installed, """
import json
import envs
import jax, jax.numpy as jnp, numpy as np
from envs import make_env
from envs.panda import xml_path
env = make_env("reach", backend="mujoco", mujoco_threads=1)
state = env.reset(jax.random.split(jax.random.PRNGKey(0), 2))
zero = jnp.zeros((2, env.action_dim), jnp.float32)

def body(s, _):
    s = env.step(s, zero)
    return s, s.obs

state, obs = jax.lax.scan(body, state, None, length=200)
print(json.dumps({"finite": bool(np.isfinite(np.asarray(obs)).all()), "steps": int(obs.shape[0]),
                  "xml": xml_path("reach")}))
""")
    got = json.loads(out.strip().splitlines()[-1])
    assert got["finite"] and got["steps"] == 200
    xml = Path(got["xml"]).resolve()
    assert xml.is_file() and xml.is_relative_to(bin_dir.parent.resolve()), xml


def test_vvc_finds_jsbsim_aircraft(installed):
    out = _python(installed, """
import envs
import jax, jax.numpy as jnp, numpy as np
from envs import make_env
env = make_env("vvc", num_envs=1)
try:
    state = env.reset(jax.random.split(jax.random.PRNGKey(0), 1))
    state = env.step(state, jnp.zeros((1, env.action_dim), jnp.float32))
    print(bool(np.isfinite(np.asarray(state.obs)).all()))
finally:
    env.close()
""")
    assert out.strip().splitlines()[-1] == "True"


def test_msr_train_runs_and_records_the_version(installed):
    bin_dir, work, env = installed
    run_dir = work / "run"
    _run([bin_dir / "msr-train", "--algo", "her", "--task", "point", "--total-steps", "4000", "--algo.chunk-steps",
          "2000", "--no-progress", "--eval-episodes", "20", "--continuity-goals", "0", "--run-dir", run_dir],
         cwd=work, env=env)
    version = _python(installed, "import msr_jax; print(msr_jax.__version__)").strip()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["steps"] > 0 and summary["machine"]["msr_jax"] == version
    assert json.loads((run_dir / "config.json").read_text())["msr_jax_version"] == version


def test_msr_reproduce_help(installed):
    bin_dir, work, env = installed
    assert "--task" in _run([bin_dir / "msr-reproduce", "--help"], cwd=work, env=env).stdout
