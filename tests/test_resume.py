"""Nothing lost: exact resume after SIGKILL, determinism, divergence guard,
signals, and clear errors for missing or corrupt checkpoints."""

import json
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import train

ROOT = Path(__file__).resolve().parents[1]
SMALL = {
    "sac": ["--algo", "sac", "--total-steps", "8000", "--algo.chunk-steps", "2000", "--algo.learning-starts", "500"],
    "her": ["--algo", "her", "--task", "point_sparse", "--total-steps", "8000", "--algo.chunk-steps", "2000",
            "--algo.learning-starts", "500"],
    "ppo": ["--algo", "ppo", "--total-steps", "32768", "--algo.chunk-steps", "8192"],
    # Panda Reach, HER: 4 envs, 4 chunks of 25 vector steps, small networks.
    "her-reach": ["--algo", "her", "--task", "reach", "--num-envs", "4", "--total-steps", "400",
                  "--algo.chunk-steps", "100", "--algo.learning-starts", "100", "--algo.batch-size", "64",
                  "--algo.hidden", "32", "32", "--algo.updates-per-step", "1"],
}
COMMON = ["--no-progress", "--eval-episodes", "50", "--continuity-goals", "0", "--checkpoint-every", "1"]


def _main(run_dir, *argv):
    return train.main([*COMMON, *argv, "--run-dir", str(run_dir)])


def _spawn(run_dir, *argv):
    return subprocess.Popen([sys.executable, str(ROOT / "train.py"), *COMMON, *argv, "--run-dir", str(run_dir)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_checkpoint(run_dir, chunk, proc, timeout=240):
    target = Path(run_dir) / "checkpoints" / str(chunk)
    t0 = time.time()
    while not target.is_dir():
        assert proc.poll() is None, proc.communicate()
        assert time.time() - t0 < timeout, "no checkpoint appeared"
        time.sleep(0.05)


@pytest.mark.parametrize("algo", ["sac", "her", "ppo", "her-reach"])
def test_sigkilled_run_resumes_to_bit_identical_params(tmp_path, algo):
    _main(tmp_path / "full", *SMALL[algo])
    kill_after = random.Random(algo).randint(1, 2)  # 4 chunks: die after chunk 1 or 2
    proc = _spawn(tmp_path / "cut", *SMALL[algo])
    _wait_for_checkpoint(tmp_path / "cut", kill_after, proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (tmp_path / "cut" / "summary.json").exists()

    out = train.main(["--resume", str(tmp_path / "cut"), "--no-progress"])
    assert out["summary"]["resumed_at_chunk"] >= kill_after
    full, cut = (tmp_path / d / "params.msgpack" for d in ("full", "cut"))
    assert full.read_bytes() == cut.read_bytes()
    assert (tmp_path / "full" / "metrics.csv").read_text() == (tmp_path / "cut" / "metrics.csv").read_text()


def test_same_config_and_seed_give_identical_metrics(tmp_path):
    _main(tmp_path / "a", *SMALL["ppo"], "--seed", "3")
    _main(tmp_path / "b", *SMALL["ppo"], "--seed", "3")
    a, b = ((tmp_path / d / "metrics.csv").read_text() for d in "ab")
    assert a == b and len(a.splitlines()) == 5
    _main(tmp_path / "c", *SMALL["ppo"], "--seed", "4")
    assert (tmp_path / "c" / "metrics.csv").read_text() != a


def test_divergence_stops_with_the_chunk_and_quantity_and_keeps_good_checkpoint(tmp_path, capsys):
    # Chunk 0 is all random warm-up (learning_starts = chunk size); chunk 1 learns at lr 1e30.
    argv = ["--algo", "sac", "--total-steps", "8000", "--algo.chunk-steps", "2000", "--algo.learning-starts", "2008",
            "--algo.lr", "1e30"]
    with pytest.raises(SystemExit) as exit_info:
        _main(tmp_path / "r", *argv)
    assert exit_info.value.code == 1
    err = capsys.readouterr().err
    assert "chunk 1: non-finite" in err and "Last good checkpoint: chunk 1" in err
    assert any(q in err for q in ("q_loss", "actor_loss", "q_params", "actor_params"))
    assert sorted(p.name for p in (tmp_path / "r" / "checkpoints").iterdir()) == ["1"]


def test_sigterm_saves_a_checkpoint_and_the_run_resumes(tmp_path):
    proc = _spawn(tmp_path / "r", *SMALL["ppo"], "--checkpoint-every", "100")
    # --checkpoint-every 100: only the signal (or the end) makes a checkpoint.
    metrics = tmp_path / "r" / "metrics.csv"
    t0 = time.time()
    while not (metrics.exists() and len(metrics.read_text().splitlines()) >= 2):
        assert proc.poll() is None and time.time() - t0 < 240
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    saved = [int(p.name) for p in (tmp_path / "r" / "checkpoints").iterdir()]
    assert len(saved) == 1 and 1 <= saved[0] < 4
    out = train.main(["--resume", str(tmp_path / "r"), "--no-progress"])
    assert out["summary"]["resumed_at_chunk"] == saved[0]


def test_resume_without_a_run_or_checkpoint_fails_clearly(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        train.main(["--resume", str(tmp_path / "nothing")])
    assert e.value.code == 2 and "no run there" in capsys.readouterr().err
    run = tmp_path / "r"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"args": {"algo": "ppo"}}))
    with pytest.raises(SystemExit) as e:
        train.main(["--resume", str(run)])
    assert e.value.code == 2 and "no checkpoints" in capsys.readouterr().err


def test_corrupt_checkpoint_fails_with_a_message_not_a_traceback(tmp_path):
    _main(tmp_path / "r", *SMALL["ppo"])
    # Every checkpoint: with one good one left, --resume would fall back to it.
    ckpt = tmp_path / "r" / "checkpoints"
    for f in ckpt.rglob("*"):
        if f.is_file():
            f.write_bytes(b"garbage")
    p = subprocess.run([sys.executable, str(ROOT / "train.py"), "--resume", str(tmp_path / "r"), "--no-progress"],
                       cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert p.returncode == 1, p.stderr
    assert "could not be read" in p.stderr and "Traceback" not in p.stderr
    assert sorted(p.name for p in ckpt.iterdir() if p.is_dir()) == ["2", "3", "4"]  # nothing deleted or moved


def test_time_budget_stops_early_evaluates_and_resume_finishes_bit_identical(tmp_path):
    _main(tmp_path / "full", *SMALL["ppo"])
    # A budget of ~0: the first chunk (compilation included) already spends it.
    out = _main(tmp_path / "cut", *SMALL["ppo"], "--time-budget", "1e-6")
    s = out["summary"]
    assert s["stopped_by_time_budget"] and s["steps"] == 8192 and s["planned_steps"] == 32768
    assert 0.0 <= s["success_rate"] <= 1.0 and (tmp_path / "cut" / "checkpoints" / "1").is_dir()
    out = train.main(["--resume", str(tmp_path / "cut"), "--no-progress", "--time-budget", "60"])
    assert not out["summary"]["stopped_by_time_budget"] and out["summary"]["steps"] == 32768
    full, cut = (tmp_path / d / "params.msgpack" for d in ("full", "cut"))
    assert full.read_bytes() == cut.read_bytes()


def test_a_run_written_before_config_json_had_a_version_still_resumes(tmp_path):
    # tests/data/v1-run: HER on point, stopped by its time budget after chunk 1 of 4, written by
    # train.py when config.json held its flat flags ("args") beside the algorithm config.
    from msr_jax import experiment

    run = tmp_path / "v1"
    shutil.copytree(ROOT / "tests" / "data" / "v1-run", run)
    expected = (experiment.Experiment.from_preset("her", "point", "fast")
                .with_algo(total_steps=4000, chunk_steps=1000, learning_starts=200, buffer_size=512, batch_size=64,
                           hidden=(16, 16))
                .with_run(run_dir="/tmp/v1run", eval_episodes=10, continuity_goals=0, time_budget=1e-6,
                          checkpoint_every=1, progress=False))
    assert experiment.load(run) == expected
    first_row = (run / "metrics.csv").read_text().splitlines()[:2]
    out = train.main(["--resume", str(run), "--no-progress", "--time-budget", "60"])
    s = out["summary"]
    assert s["resumed_at_chunk"] == 1 and s["steps"] == 4000 and not s["stopped_by_time_budget"]
    rows = (run / "metrics.csv").read_text().splitlines()
    assert rows[:2] == first_row and [r.split(",")[0] for r in rows[1:]] == ["0", "1", "2", "3"]


def test_resume_refuses_options_it_would_otherwise_ignore(tmp_path, capsys):
    _main(tmp_path / "r", *SMALL["ppo"], "--time-budget", "1e-6")
    with pytest.raises(SystemExit) as e:
        train.main(["--resume", str(tmp_path / "r"), "--algo.lr", "0.1", "--eval-episodes", "7"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "--algo.lr" in err and "--eval-episodes" in err and err.count("\n") == 1
