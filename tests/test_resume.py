"""Nothing lost: exact resume after SIGKILL, determinism, divergence guard,
signals, and clear errors for missing or corrupt checkpoints."""

import errno
import json
import os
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


@pytest.fixture(scope="module")
def full_runs(tmp_path_factory):
    """Uninterrupted runs of SMALL[algo] (seed 0), made once per module on first use."""
    done = {}

    def get(algo: str) -> Path:
        if algo not in done:
            done[algo] = tmp_path_factory.mktemp(f"full-{algo}")
            _main(done[algo], *SMALL[algo])
        return done[algo]

    return get


def _same_run(a: Path, b: Path) -> None:
    assert (a / "params.msgpack").read_bytes() == (b / "params.msgpack").read_bytes()
    assert (a / "metrics.csv").read_text() == (b / "metrics.csv").read_text()


def _spawn(run_dir, *argv):
    return subprocess.Popen([sys.executable, str(ROOT / "train.py"), *COMMON, *argv, "--run-dir", str(run_dir)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_checkpoint(run_dir, chunk, proc, timeout=240):
    target = Path(run_dir) / "checkpoints" / str(chunk) / "sha256.json"  # written last
    t0 = time.time()
    while not target.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.time() - t0 < timeout, "no checkpoint appeared"
        time.sleep(0.05)


@pytest.mark.parametrize("algo", ["sac", "her", "ppo", "her-reach"])
def test_sigkilled_run_resumes_to_bit_identical_params(tmp_path, full_runs, capsys, algo):
    kill_after = random.Random(algo).randint(1, 2)  # 4 chunks: die after chunk 1 or 2
    proc = _spawn(tmp_path / "cut", *SMALL[algo])
    _wait_for_checkpoint(tmp_path / "cut", kill_after, proc)
    if algo == "ppo":  # the live run holds its dir: neither --overwrite nor --resume may touch it
        for argv in (["--overwrite", *SMALL[algo], "--run-dir"], ["--resume"]):
            with pytest.raises(SystemExit) as e:
                train.main([*argv, str(tmp_path / "cut"), "--no-progress"])
            err = capsys.readouterr().err
            assert e.value.code == 2 and f"is in use by process {proc.pid};" in err and err.count("\n") == 1
            assert proc.poll() is None
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (tmp_path / "cut" / "summary.json").exists()

    out = train.main(["--resume", str(tmp_path / "cut"), "--no-progress"])  # the kernel dropped the lock
    assert out["summary"]["resumed_at_chunk"] >= kill_after
    _same_run(full_runs(algo), tmp_path / "cut")


def test_same_config_and_seed_give_identical_metrics(tmp_path, full_runs):
    _main(tmp_path / "b", *SMALL["ppo"], "--seed", "0")
    a = (full_runs("ppo") / "metrics.csv").read_text()
    assert (tmp_path / "b" / "metrics.csv").read_text() == a and len(a.splitlines()) == 5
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
    assert sorted(p.name for p in (tmp_path / "r" / "checkpoints").iterdir() if p.name.isdigit()) == ["1"]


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
    saved = [int(p.name) for p in (tmp_path / "r" / "checkpoints").iterdir() if p.name.isdigit()]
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


def test_time_budget_stops_early_evaluates_and_resume_finishes_bit_identical(tmp_path, full_runs, capsys):
    # A budget of ~0: the first chunk already spends it.
    out = _main(tmp_path / "cut", *SMALL["ppo"], "--time-budget", "1e-6")
    s = out["summary"]
    assert s["stopped_by_time_budget"] and s["steps"] == 8192 and s["planned_steps"] == 32768
    assert 0.0 <= s["success_rate"] <= 1.0 and (tmp_path / "cut" / "checkpoints" / "1").is_dir()
    capsys.readouterr()
    out = train.main(["--resume", str(tmp_path / "cut"), "--no-progress", "--time-budget", "60"])
    s = out["summary"]
    assert not s["stopped_by_time_budget"] and s["steps"] == 32768 and s["steps_this_process"] == 3 * 8192
    # The summary line counts what this process trained, and its speed over those chunks.
    assert (f"\n24,576 steps per seed from 8,192 (now 32,768) × 1 seed(s) in {s['wall_time_s']:.0f} s "
            f"(compile {s['compile_time_s']:.0f} s, training {s['train_time_s']:.0f} s, evaluation "
            f"{s['eval_time_s']:.0f} s); {s['steps_per_second']:,.0f} env steps/s") in capsys.readouterr().out
    _same_run(full_runs("ppo"), tmp_path / "cut")
    # The resumed process's speed is over the 3 chunks it trained, as timing.csv has them.
    import csv

    rows = list(csv.DictReader(open(tmp_path / "cut" / "timing.csv")))
    assert [r["chunk"] for r in rows] == ["0", "1", "2", "3"]
    assert s["train_time_s"] == pytest.approx(sum(float(r["chunk_s"]) for r in rows[1:]))
    assert s["steps_per_second"] == pytest.approx(3 * 8192 / s["train_time_s"])


def test_resuming_a_finished_run_evaluates_again_and_keeps_its_speed(tmp_path, full_runs, capsys):
    run = tmp_path / "done"
    shutil.copytree(full_runs("ppo"), run)
    before = json.loads((run / "summary.json").read_text())
    (run / "summary.json").unlink()  # as after a Ctrl-C in the final evaluation: no speed to keep
    capsys.readouterr()
    out = train.main(["--resume", str(run), "--no-progress"])["summary"]
    log = capsys.readouterr().out
    assert "nan" not in log and "steps/s" not in log
    said = f"\nevaluated the policy trained before (32,768 steps per seed × 1 seed(s)) in {out['wall_time_s']:.0f} s"
    assert said in log
    (run / "summary.json").write_text(json.dumps(before))
    out = train.main(["--resume", str(run), "--no-progress"])["summary"]
    assert out["resumed_at_chunk"] == 4 and out["steps"] == 32768
    for k in ("steps_per_second", "steps_per_second_per_seed", "compile_time_s", "train_time_s"):
        assert out[k] == before[k] and before[k] > 0
    assert out["success_rate"] == before["success_rate"]  # the same policy on the same goals


def test_ctrl_c_in_the_final_evaluation_exits_130_and_resume_total_steps_trains_on(tmp_path, full_runs,
                                                                                   monkeypatch, capsys):
    from msr_jax.eval.evaluator import Evaluator

    def interrupted(self, params, keys):
        raise KeyboardInterrupt

    monkeypatch.setattr(Evaluator, "__call__", interrupted)
    half = [a if a != "32768" else "16384" for a in SMALL["ppo"]]
    with pytest.raises(SystemExit) as e:
        _main(tmp_path / "r", *half)
    out = capsys.readouterr().out
    assert e.value.code == 130 and "interrupted during the final evaluation" in out and "Traceback" not in out
    assert "evaluating: done" not in out  # the phase was cut short
    monkeypatch.undo()
    # The checkpoint of chunk 2 was saved before the evaluation; a larger --total-steps trains on
    # from it, to what a run of that length from the start gives.
    out = train.main(["--resume", str(tmp_path / "r"), "--no-progress", "--total-steps", "32768"])["summary"]
    assert out["resumed_at_chunk"] == 2 and out["steps"] == 32768
    _same_run(full_runs("ppo"), tmp_path / "r")
    assert json.loads((tmp_path / "r" / "config.json").read_text())["experiment"]["algo"]["total_steps"] == 32768
    from msr_jax.runner import background

    def compiled(*_):
        raise AssertionError("compiled before refusing")

    monkeypatch.setattr(background.Compiling, "__init__", compiled)
    with pytest.raises(SystemExit) as e:  # shorter than trained: refused in one line, before compiling
        train.main(["--resume", str(tmp_path / "r"), "--no-progress", "--total-steps", "8192"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "has trained 32,768 steps per seed already" in err and err.count("\n") == 1


def test_a_full_disk_at_a_checkpoint_is_one_line_and_loses_nothing(tmp_path, full_runs, monkeypatch, capsys):
    from msr_jax.runner.checkpoint import Checkpointer

    save, calls = Checkpointer.save, []

    def disk_full_at_the_second(self, chunk, state):
        calls.append(chunk)
        if len(calls) == 2:  # as orbax reports it: its own error, the OSError as its cause
            try:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self.directory / str(chunk)))
            except OSError as err:
                raise RuntimeError("array write failed; see the cause") from err
        return save(self, chunk, state)

    monkeypatch.setattr(Checkpointer, "save", disk_full_at_the_second)
    with pytest.raises(SystemExit) as e:
        _main(tmp_path / "r", *SMALL["ppo"])
    err = capsys.readouterr().err
    assert e.value.code == 1 and err == f"error: checkpoint 2 in {tmp_path / 'r' / 'checkpoints'} could not be " \
        "written: No space left on device\n"
    monkeypatch.undo()
    # A garbled metrics.csv (the disk filled mid-row, say) costs its rows, not the run.
    (tmp_path / "r" / "metrics.csv").write_bytes(b"\xff\xfe\x00chunk,ret\n\x00\x00\xffgarbage,\n")
    train.main(["--resume", str(tmp_path / "r"), "--no-progress"])
    assert "metrics.csv: 1 unreadable row(s) left out" in capsys.readouterr().out
    full = full_runs("ppo")
    assert (full / "params.msgpack").read_bytes() == (tmp_path / "r" / "params.msgpack").read_bytes()
    rows = (tmp_path / "r" / "metrics.csv").read_text().splitlines()
    assert rows[1:] == (full / "metrics.csv").read_text().splitlines()[2:]  # chunks 1-3 again; chunk 0's lost


def test_run_dir_problems_are_one_line_before_anything_compiles(tmp_path, monkeypatch, capsys):
    from msr_jax.runner.rundir import RunDirLock

    def refused(run_dir, *argv) -> str:
        with pytest.raises(SystemExit) as e:
            train.main([*SMALL["ppo"], "--no-progress", "--run-dir", str(run_dir), *argv])
        err = capsys.readouterr().err
        assert e.value.code == 2 and err.startswith("error: ") and err.count("\n") == 1, err
        return err

    (tmp_path / "file").write_text("x")
    assert "a file is there, not a directory" in refused(tmp_path / "file")
    assert "a path component is a file" in refused(tmp_path / "file" / "r")
    assert "file name too long" in refused(tmp_path / ("r" * 300))
    with RunDirLock(tmp_path / "held"):
        assert f"in use by process {os.getpid()};" in refused(tmp_path / "held", "--overwrite")
    assert not any((tmp_path / "held").glob("*.csv"))

    def read_only(self, *a, **k):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(self))

    monkeypatch.setattr(Path, "mkdir", read_only)
    assert "read-only file system" in refused(tmp_path / "ro")


def test_a_run_written_before_config_json_had_a_version_still_resumes(tmp_path):
    # tests/data/v1-run: HER on point, stopped by its time budget after chunk 1 of 4, written by
    # train.py when config.json held its flat flags ("args") beside the algorithm config.
    from msr_jax import config_json, experiment

    run = tmp_path / "v1"
    shutil.copytree(ROOT / "tests" / "data" / "v1-run", run)
    expected = (experiment.Experiment.from_preset("her", "point", "fast")
                .with_algo(total_steps=4000, chunk_steps=1000, learning_starts=200, buffer_size=512, batch_size=64,
                           hidden=(16, 16))
                .with_run(run_dir="/tmp/v1run", eval_episodes=10, continuity_goals=0, time_budget=1e-6,
                          checkpoint_every=1, progress=False, worst_case_steps=None, eval_batch=None,
                              eval_compile=None))
    assert config_json.load(run) == expected  # the fields it predates left to the machine, as it ran then
    first_row = (run / "metrics.csv").read_text().splitlines()[:2]
    out = train.main(["--resume", str(run), "--no-progress", "--time-budget", "60"])
    s = out["summary"]
    assert s["resumed_at_chunk"] == 1 and s["steps"] == 4000 and not s["stopped_by_time_budget"]
    rows = (run / "metrics.csv").read_text().splitlines()
    assert rows[:2] == first_row and [r.split(",")[0] for r in rows[1:]] == ["0", "1", "2", "3"]


def test_resume_refuses_options_it_would_otherwise_ignore(full_runs, capsys):
    with pytest.raises(SystemExit) as e:
        train.main(["--resume", str(full_runs("ppo")), "--algo.lr", "0.1", "--algo.gamma", "0.5",
                    "--eval-episodes", "7"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "--algo.lr" in err and "--algo.gamma" in err and err.count("\n") == 1
    refused = err.split("cannot change")[0]
    assert "--eval-episodes" not in refused  # the evaluation's size may change on resume


def test_a_run_killed_inside_its_first_checkpoint_resumes_from_the_start(tmp_path, full_runs, capsys):
    # What a SIGKILL inside the very first checkpoint write leaves: the config, chunk 0's row,
    # and in checkpoints/ only the format file's temporary copy.
    full, run = full_runs("sac"), tmp_path / "cut"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "format.json.tmp").write_text('{"version": 1')
    for name in ("config.json", ".msr-jax-run"):
        shutil.copy(full / name, run / name)
    (run / "metrics.csv").write_text("\n".join((full / "metrics.csv").read_text().splitlines()[:2]) + "\n")
    capsys.readouterr()
    out = train.main(["--resume", str(run), "--no-progress"])["summary"]
    assert (f"no checkpoint in {run / 'checkpoints'} yet (the run stopped before its first was complete): training "
            "from the start") in capsys.readouterr().out
    assert out["resumed_at_chunk"] == 0 and out["steps_this_process"] == out["steps"] == 8000
    _same_run(full, run)
