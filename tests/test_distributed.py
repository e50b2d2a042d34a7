"""Two processes on localhost as one run (jax.distributed, 2 forced CPU devices each): one
seed's envs split over the 4 devices of both, process 0 writing the run dir. A SIGKILL of
one process stops the other (JAX's heartbeat), the last checkpoint stays good, and a resume
on two processes ends where one process on 4 devices ends."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from test_devices import _params, _train

ROOT = Path(__file__).resolve().parents[1]
RUN = ["--algo", "ppo", "--task", "point", "--total-steps", "24576", "--algo.chunk-steps", "4096",
       "--eval-episodes", "20", "--continuity-goals", "0", "--no-progress", "--log", "none", "--checkpoint-every", "1"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _start(*argv, devices=2):
    port = _free_port()
    procs = []
    for pid in (0, 1):
        env = {**os.environ, "JAX_COORDINATOR_ADDRESS": f"localhost:{port}", "JAX_NUM_PROCESSES": "2",
               "JAX_PROCESS_ID": str(pid), "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") +
                                                         f" --xla_force_host_platform_device_count={devices}").strip()}
        procs.append(subprocess.Popen([sys.executable, str(ROOT / "train.py"), *argv], cwd=ROOT, env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    return procs


@pytest.mark.slow
def test_two_processes_train_one_run_survive_a_kill_and_resume(tmp_path):
    from msr_jax.runner.checkpoint import Checkpointer

    run = tmp_path / "run"
    procs = _start(*RUN, "--run-dir", str(run))
    digest = run / "checkpoints" / "2" / "sha256.json"
    deadline = time.time() + 400
    while not digest.exists() and time.time() < deadline and procs[0].poll() is None:
        time.sleep(0.2)
    assert digest.exists(), procs[0].communicate()[1][-3000:]
    procs[1].send_signal(signal.SIGKILL)
    t0 = time.time()
    _, err = procs[0].communicate(timeout=120)  # JAX stops it: a peer stopped sending heartbeats
    assert procs[0].returncode != 0 and time.time() - t0 < 90
    assert "another task died" in err
    procs[1].wait()
    ckpt = Checkpointer(run)
    assert ckpt.latest_verified() >= 2 and ckpt.verify(2) is None
    ckpt.close()
    assert not (run / "summary.json").exists()

    procs = _start("--resume", str(run), "--no-progress")
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs[0][1][-3000:]
    assert "data parallel: each seed's 64 envs split over 4 devices" in outs[0][0]
    assert "resumed" in outs[0][0] and "chunk 6/6" in outs[0][0] and "chunk" not in outs[1][0]  # process 0 reports
    summary = json.loads((run / "summary.json").read_text())
    assert summary["steps"] == 24576 and len(summary["machine"]["devices"]) == 4

    # One process on 4 devices, uninterrupted: the same program, so the same parameters.
    one = _train(tmp_path / "one", *RUN, devices=4)
    assert one["success_rate"] == pytest.approx(summary["success_rate"], abs=0.05)
    for a, b in zip(_params(tmp_path / "one"), _params(run)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)


VVC = ["--algo", "ppo", "--task", "vvc", "--num-envs", "4", "--total-steps", "256", "--algo.chunk-steps", "128",
       "--algo.n-steps", "32", "--algo.minibatch-size", "32", "--algo.hidden", "16", "16", "--eval-episodes", "4",
       "--continuity-goals", "0", "--no-progress", "--log", "none"]


@pytest.mark.slow
def test_two_processes_fly_each_their_own_aircraft_on_vvc(tmp_path):
    """VVC's simulators split per process: two processes of one device each, each flying its
    device's 2 of the 4 aircraft in its own pool, train what one process on one device does
    with one pool of all 4 (to float rounding)."""
    procs = _start(*VVC, "--run-dir", str(tmp_path / "two"), devices=1)
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs[0][1][-3000:] + outs[1][1][-3000:]
    assert "data parallel: each seed's 4 envs split over 2 devices" in outs[0][0]
    _train(tmp_path / "one", *VVC, devices=1)
    for a, b in zip(_params(tmp_path / "one"), _params(tmp_path / "two")):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)


def test_reproduce_refuses_several_processes(monkeypatch, capsys):
    from msr_jax import reproduce

    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "localhost:1")
    with pytest.raises(SystemExit) as e:
        reproduce.main(["--task", "point", "--out", "/nonexistent/x"])
    assert e.value.code == 2 and "reproduce runs in one process" in capsys.readouterr().err


def test_distributed_environment_is_checked(monkeypatch):
    from msr_jax.runner import distributed

    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "localhost:1")
    monkeypatch.setenv("JAX_NUM_PROCESSES", "two")
    with pytest.raises(ValueError, match="JAX_NUM_PROCESSES: must be an integer"):
        distributed.initialize()
    monkeypatch.setenv("JAX_NUM_PROCESSES", "2")
    monkeypatch.setenv("JAX_PROCESS_ID", "2")
    with pytest.raises(ValueError, match=r"JAX_PROCESS_ID: must be in \[0, JAX_NUM_PROCESSES = 2\)"):
        distributed.initialize()
