"""Seeds split over devices: the same command on 4 (forced CPU) devices trains each seed as
one device does, and a checkpoint of one layout resumes on another.

Bit for bit is out of reach on XLA:CPU: the partitioned program rounds apart from the
one-device program in the last float32 bits, as a batch of 4 vmapped seeds does from a batch
of 1, and training on amplifies that (about 1e-7 after a few hundred updates on one jaxlib,
up to 3e-5 on jaxlib 0.10.2 after a resume onto 2 devices). A seed that trained on the wrong
device's data, or a resume from the wrong chunk, shows up as differences of order 0.1, so the
seeds' parameters must agree to 1e-3."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
RUN = ["--algo", "her", "--task", "point", "--num-seeds", "4", "--total-steps", "4000", "--algo.chunk-steps", "1000",
       "--algo.learning-starts", "200", "--algo.hidden", "16", "16", "--eval-episodes", "20", "--continuity-goals", "0",
       "--no-progress", "--checkpoint-every", "1", "--log", "none"]


def _train(run_dir, *argv, devices=4):
    env = {**os.environ, "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") +
                                       f" --xla_force_host_platform_device_count={devices}").strip()}
    p = subprocess.run([sys.executable, str(ROOT / "train.py"), *argv, "--run-dir", str(run_dir)], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads((Path(run_dir) / "summary.json").read_text())


def _params(run_dir):
    from flax import serialization

    return jax.tree.leaves(serialization.msgpack_restore((Path(run_dir) / "params.msgpack").read_bytes()))


@pytest.mark.slow
def test_seeds_split_over_four_devices_train_what_one_device_trains(tmp_path):
    four = _train(tmp_path / "four", *RUN)  # --devices all: 4 seeds, one per device
    assert len(four["machine"]["devices"]) == 4
    got = _params(tmp_path / "four")
    _train(tmp_path / "one", *RUN, "--devices", "1")  # the four seeds vmapped on one device
    assert len({float(np.asarray(got[0])[i].ravel()[0]) for i in range(4)}) == 4  # four different seeds
    for a, b in zip(_params(tmp_path / "one"), got):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0.0, atol=1e-3)
    # A checkpoint written on 4 devices resumes on 2 to the same end.
    cut = tmp_path / "cut"
    shutil.copytree(tmp_path / "four", cut)
    for d in (cut / "checkpoints").iterdir():
        if d.name.isdigit() and int(d.name) > 2:
            shutil.rmtree(d)
    for f in ("summary.json", "params.msgpack"):
        (cut / f).unlink()
    _train(cut, "--resume", str(cut), "--no-progress", devices=2)
    for a, b in zip(_params(cut), got):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0.0, atol=1e-3)


def test_devices_must_be_all_or_a_count(capsys):
    import train

    with pytest.raises(SystemExit) as e:
        train.main(["--devices", "many", "--no-progress", "--run-dir", "/nonexistent/x"])
    assert e.value.code == 2 and "--devices: must be 'all' or a count >= 1" in capsys.readouterr().err


SHORT = ["--task", "point", "--eval-episodes", "20", "--continuity-goals", "0", "--no-progress", "--log", "none"]


@pytest.mark.slow
@pytest.mark.parametrize("algo, extra", [
    ("ppo", ["--total-steps", "8192", "--algo.chunk-steps", "4096"]),
    ("her", ["--total-steps", "3000", "--algo.chunk-steps", "1000", "--algo.learning-starts", "200",
             "--algo.hidden", "16", "16"]),
])
def test_one_seed_split_over_devices_trains_what_one_device_trains(tmp_path, algo, extra):
    """Data parallel: one seed's envs (and HER's replay) split over 2 and 4 devices, gradients
    reduced by XLA; the same global batch, so the same updates up to float rounding."""
    _train(tmp_path / "one", "--algo", algo, *SHORT, *extra, "--devices", "1")
    ref = _params(tmp_path / "one")
    for devices in ((2, 4) if algo == "ppo" else (4,)):
        _train(tmp_path / str(devices), "--algo", algo, *SHORT, *extra, "--devices", str(devices))
        got = _params(tmp_path / str(devices))
        assert len(got) == len(ref)
        for a, b in zip(ref, got):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_data_parallel_ppo_learns_point(tmp_path):
    """The fast PPO preset on `point`, its 64 envs split over 4 devices: >= 90 % success."""
    flags = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()
    env = {**os.environ, "XLA_FLAGS": flags}
    p = subprocess.run([sys.executable, str(ROOT / "train.py"), "--algo", "ppo", "--task", "point",
                        "--eval-episodes", "200", "--continuity-goals", "0", "--no-progress", "--log", "none",
                        "--run-dir", str(tmp_path / "run")],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "data parallel: each seed's 64 envs split over 4 devices" in p.stdout
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["success_rate"] >= 0.9
