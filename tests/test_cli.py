"""train.py fails fast, in one line, on bad input, and never overwrites a run."""

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _cli(*argv, cwd=ROOT):
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, str(ROOT / "train.py"), *argv], cwd=cwd, capture_output=True, text=True,
                       timeout=120)
    return p, time.perf_counter() - t0


BAD_OPTIONS = [
    (["--algo", "dqn"], "algo"),
    (["--task", "moon"], "unknown task"),
    (["--preset", "slow"], "preset"),
    (["--bogus-option", "1"], "bogus"),
    (["--algo.batch-size", "0"], "batch_size"),
    (["--algo.nonsense", "3"], "nonsense"),
    (["--algo.batch-size", "abc"], "--algo.batch-size: an integer, got abc"),
    (["--kl-direction", "foo"], "invalid choice 'foo' for argument '--kl-direction'. Expected one of"),
    (["--task"], "argument --task: expected one argument"),
    (["--msr", "--algo.msr.num-perturbations", "0"], "num_perturbations"),
    (["--msr", "--algo.msr.beta", "-1"], "beta"),
    (["--msr", "--algo.msr.strength", "-0.5"], "strength"),
    (["--msr", "--algo.msr.precision", "float16"], "precision"),
    (["--msr", "--algo.msr.epsilon", "0.1", "0.1", "0.1"], "epsilon"),
    (["--msr", "--algo.msr.epsilon", "-0.1"], "epsilon"),
    (["--num-seeds", "0"], "num_seeds"),
    (["--total-steps", "-5"], "total_steps"),
    (["--algo.batch-size", "300000"], "batch_size"),
    (["--algo", "ppo", "--algo.minibatch-size", "1000"], "minibatch_size"),
    (["--time-budget", "0"], "time-budget"),
    (["--continuity-grid", "4"], "--continuity-grid: must be odd and >= 3 (g at the centre), got 4"),
    (["--continuity-grid", "1"], "--continuity-grid: must be odd and >= 3"),
    # Each of these passed the checks above once and failed only after compiling:
    (["--algo.activation", "foo"], "'--algo.activation'. Expected one of ('relu', 'tanh'"),
    (["--algo.lr", "inf"], "lr: must be a finite number"),
    (["--algo.init-alpha", "inf"], "init_alpha: must be a finite number"),
    (["--algo.target-entropy", "nan"], "target_entropy: must be a finite number"),
    (["--msr", "--algo.msr.strength", "inf"], "strength must be a finite number"),
    (["--msr", "--algo.msr.beta", "inf"], "beta must be a finite number"),
    (["--msr", "--algo.msr.epsilon", "inf", "inf"], "epsilon must be None, a finite number"),
    (["--seed", str(10**20)], "--seed: must be <="),
    (["--algo.buffer-size", str(10**12)], "buffer_size: must fit in int32"),
    (["--algo", "ppo", "--algo.lr", "nan"], "lr: must be a finite number"),
]


@pytest.mark.parametrize("argv,needle", BAD_OPTIONS)
def test_invalid_options_fail_before_compiling_with_a_reason(tmp_path, argv, needle):
    err = _refused(tmp_path / "r", *argv)
    assert needle in err
    assert not (tmp_path / "r").exists()  # nothing written, so the corrected rerun is not refused


def _refused(run_dir, *argv, code=2) -> str:
    """train.main exits with `code` and one line on stderr (a traceback would raise instead)."""
    import train

    with pytest.raises(SystemExit) as exit_info:
        train.main([*argv, "--no-progress", "--run-dir", str(run_dir)])
    assert exit_info.value.code == code
    return _last_err()


_CAPSYS = {}


@pytest.fixture(autouse=True)
def _keep_capsys(capsys):
    _CAPSYS["it"] = capsys
    yield


def _last_err() -> str:
    """stderr: one line, tyro's own errors (what it cannot parse) included."""
    err = _CAPSYS["it"].readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err, err
    return err


def test_a_bad_option_in_a_fresh_process_is_refused_without_a_traceback(tmp_path):
    p, _ = _cli("--algo.activation", "foo", "--run-dir", str(tmp_path / "r"))
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert "Expected one of ('relu', 'tanh'" in p.stderr and not (tmp_path / "r").exists()


def test_a_run_dir_holding_a_run_is_not_overwritten(tmp_path):
    run = tmp_path / "r"
    run.mkdir()
    (run / ".msr-jax-run").write_text("")  # a run dir of ours
    (run / "summary.json").write_text("{}")
    p, _ = _cli("--run-dir", str(run))
    assert p.returncode == 2 and "already holds a run" in p.stderr
    assert (run / "summary.json").read_text() == "{}"


def test_a_plain_log_shows_each_phase_the_steps_that_run_and_an_inert_msr(tmp_path, capsys, monkeypatch):

    import train
    from msr_jax.runner import background

    result = background.Compiling.result

    def said_when_run(self):  # the chunk's executable, printing a line when it starts to run
        chunk = result(self)

        def run(*args):
            print("<the first chunk starts>")
            return chunk(*args)

        return run

    monkeypatch.setattr(background.Compiling, "result", said_when_run)
    from envs.core import GoalEnv

    counts = {"worker_deaths": 2, "hangs": 1, "restarts": 3}  # what a host env would count
    faults = "host simulators: 2 worker death(s), 1 hang(s), 3 restart(s)"
    monkeypatch.setattr(GoalEnv, "fault_counts", lambda self: counts)
    out = train.main(["--algo", "ppo", "--msr", "--total-steps", "100", "--eval-episodes", "20",
                      "--continuity-goals", "0", "--no-progress", "--run-dir", str(tmp_path / "r")])
    s, log = out["summary"], capsys.readouterr().out
    # The header states what runs: a whole number of PPO rollouts, not the 100 asked.
    header = re.search(r"ppo-point-msr: ([\d,]+) env steps per seed \(asked 100: 1 chunks of ([\d,]+), a whole "
                       r"number of rollouts of (\d+) envs\)", log)
    assert header, log
    assert int(header[1].replace(",", "")) == s["steps"] == s["planned_steps"] > 100
    lines = log.splitlines()
    at = {k: next(i for i, line in enumerate(lines) if line.startswith(k))
          for k in ("compiling: the training chunk", "compiling: done in", "training: 1 chunk(s) to go",
                    "<the first chunk starts>", "chunk 1/1:", "evaluating: 20 episodes", "evaluating: done in",
                    faults, "success ")}
    assert list(at.values()) == sorted(at.values()), log  # the phases in order, each in its own line
    assert s["host_faults"] == counts  # said at the end of the run in a line, and kept in summary.json as counts
    assert re.search(r"chunk 1/1: .* ETA 0:00", log)
    # PPO's KL on `point` stays far below beta = 0.1: MSR never acts, and the run says so.
    assert not s["msr_ever_active"] and s["train_msr_active"] == 0.0 and 0 < s["train_msr_kl"] < 0.1
    assert "(never active: KL stayed below β; MSR changed nothing)" in log
    # Speed over the chunks this process trained; compilation apart.
    assert s["steps_per_second"] == pytest.approx(s["steps"] / s["train_time_s"])
    assert 0 < s["compile_time_s"] and s["train_time_s"] < s["wall_time_s"]
    # TensorBoard (the default --log) got every number of every metrics.csv row, at its env step.
    import csv

    rows = list(csv.DictReader(open(tmp_path / "r" / "metrics.csv")))
    events = _tensorboard_scalars(tmp_path / "r")
    for row in rows:
        step = int(float(row["env_steps"]))
        for k, v in row.items():
            if k != "chunk" and v not in ("", "nan"):
                assert events[(k, step)] == pytest.approx(float(v), rel=1e-6), k


def _tensorboard_scalars(run_dir) -> dict:
    """{(tag, step): value} read from the TFRecord event files: 8-byte length, 4-byte CRC,
    the Event proto, 4-byte CRC, again and again."""
    import struct

    from tensorboardX.proto import event_pb2

    out = {}
    files = sorted(run_dir.glob("events.out.tfevents.*"))
    assert files, "no event file"
    for f in files:
        data = f.read_bytes()
        at = 0
        while at < len(data):
            (n,) = struct.unpack("<Q", data[at:at + 8])
            event = event_pb2.Event.FromString(data[at + 12:at + 12 + n])
            at += 12 + n + 4
            for v in event.summary.value:
                out[(v.tag, event.step)] = v.simple_value
    return out


def test_a_dir_that_is_not_a_run_of_ours_is_refused_untouched_even_with_overwrite(tmp_path):
    mine = tmp_path / "d"
    mine.mkdir()
    (mine / "config.json").write_text('{"my": "settings"}')
    for extra in ([], ["--overwrite"]):
        err = _refused(mine, *extra)
        assert err.startswith(f"error: run dir {mine}: not a run dir of msr-jax (it holds config.json)"), err
    assert sorted(p.name for p in mine.iterdir()) == ["config.json"]  # not even a lock file
    assert (mine / "config.json").read_text() == '{"my": "settings"}'


def test_only_an_empty_marked_or_pre_mark_run_dir_is_reused_and_overwrite_clears_it_whole(tmp_path):
    import shutil

    from msr_jax.runner.rundir import MARK, RunDirError, prepare_run_dir

    empty = tmp_path / "empty"
    empty.mkdir()
    assert prepare_run_dir(empty) == empty and (empty / MARK).is_file()
    (empty / "config.json").write_text("{}")  # a run of ours that stopped before its first chunk
    prepare_run_dir(empty)
    assert [p.name for p in empty.iterdir()] == [MARK]
    # A run written before the mark: only a run's files and its own config.json.
    old = tmp_path / "v1"
    shutil.copytree(ROOT / "tests" / "data" / "v1-run", old)
    with pytest.raises(RunDirError, match="already holds a run"):
        prepare_run_dir(old)
    (old / "heatmap.png").write_bytes(b"png")
    (old / "events.out.tfevents.1.host").write_bytes(b"tb")
    prepare_run_dir(old, overwrite=True)
    assert [p.name for p in old.iterdir()] == [MARK]
    # The same files beside one a run never writes: not ours, whatever the flag.
    shutil.copytree(ROOT / "tests" / "data" / "v1-run", tmp_path / "v1b")
    (tmp_path / "v1b" / "notes.txt").write_text("mine")
    with pytest.raises(RunDirError, match="not a run dir of msr-jax"):
        prepare_run_dir(tmp_path / "v1b", overwrite=True)
    assert (tmp_path / "v1b" / "notes.txt").read_text() == "mine"


def test_an_empty_run_dir_or_resume_path_is_refused_not_taken_for_the_current_dir(tmp_path, monkeypatch):
    import train

    monkeypatch.chdir(tmp_path)  # where an empty path would write
    for argv, needle in ((["--run-dir", ""], "--run-dir: must name a directory"),
                         (["--resume", ""], "--resume: must name a run dir")):
        with pytest.raises(SystemExit) as e:
            train.main([*argv, "--no-progress"])
        assert e.value.code == 2 and _last_err().startswith(f"error: {needle}")
    assert list(tmp_path.iterdir()) == []


def test_more_devices_than_the_machine_has_are_refused_and_fewer_used_are_said(tmp_path):
    import jax

    from msr_jax.runner.devices import fewer_than_asked

    n = len(jax.devices())
    err = _refused(tmp_path / "r", "--devices", str(n + 2), "--num-seeds", "4")
    assert err == f"error: --devices {n + 2}: this machine has {n} {jax.default_backend()} device(s)"
    assert not (tmp_path / "r").exists()
    # 4 seeds on --devices 3: gcd(3, 4) = 1 device for the seeds, and 8 envs split over at most 2 of 3.
    assert fewer_than_asked("3", 2, 4, 8) == ("--devices 3: running on 2 of them, the most that divide the 4 "
                                              "seed(s) evenly (or, for one seed, its 8 envs)")
    assert fewer_than_asked("3", 3, 3, 8) is None and fewer_than_asked("all", 1, 4, 8) is None


# --------------------------------------------------------------------------- --help and unread options


def test_help_in_a_pipe_shows_every_choice_and_reads_as_paragraphs():
    env = {**os.environ, "COLUMNS": "80"}
    p = subprocess.run([sys.executable, str(ROOT / "train.py"), "--help"], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    out = p.stdout
    for flag, choices in (("--task", "{point,point_sparse,reach,push,vvc}"), ("--algo.activation", "{relu,tanh,"),
                          ("--algo.msr.margin", "{sample,batch}"), ("--algo.msr.precision", "{float32,bfloat16}"),
                          ("--algo.msr.sampler", "{uniform,adversarial}"), ("--log", "{tensorboard,wandb,none}")):
        assert f"{flag} {choices}" in out, flag
    assert " STR " not in out.replace("{None}|STR", "")  # every other STR has its choices
    assert "--devices {all}|INT" in out
    # --shape's default is auto (what it resolves to goes into config.json, not into --help)
    shape = out[out.index("--shape {"):]
    assert "(default: auto)" in shape[:shape.index("╰")]
    lines = out.splitlines()
    assert max(map(len, lines[:lines.index(next(x for x in lines if x.startswith("╭")))])) <= 80  # the description
    # An option's help is wrapped, not broken where the docstring's lines broke (mid-sentence):
    # a row followed by more of the same help ends only where the next word would not fit.
    rows = [x.strip("│").rstrip() for x in lines if x.startswith("│")]
    width = max(map(len, rows))
    for row, nxt in zip(rows, rows[1:]):
        if row.startswith("       ") and nxt.startswith("       ") and nxt.strip():
            assert len(row) + 1 + len(nxt.split()[0]) > width - 2, (row, nxt)


@pytest.mark.parametrize("argv,needle", [
    (["--algo", "sac", "--algo.her-ratio", "0.5"], "--algo.her-ratio: GC-SAC does not relabel"),
    (["--algo", "sac", "--algo.her"], "--algo.her: --algo picks"),
    (["--algo", "her", "--algo.no-her"], "--algo.her: --algo picks"),
    (["--algo.msr.beta", "0.5", "--algo.msr.num-perturbations", "4"],
     "--algo.msr.beta, --algo.msr.num-perturbations: MSR is off"),
    (["--algo", "ppo", "--algo.msr.sampler", "adversarial"], "--algo.msr.sampler: MSR is off"),
])
def test_options_the_run_would_not_read_are_refused(argv, needle):
    import train

    with pytest.raises(ValueError, match=re.escape(needle)):
        train.parse(argv)


def test_the_same_options_where_the_run_reads_them_are_taken():
    import train

    exp, _ = train.parse(["--algo", "her", "--algo.her-ratio", "0.5", "--msr", "--algo.msr.beta", "0.5"])
    assert (exp.algo.her_ratio, exp.algo.msr.beta) == (0.5, 0.5)
    with pytest.raises(ValueError, match="--algo.her-ratio: GC-SAC does not relabel"):  # typed at its default
        train.parse(["--algo", "sac", "--algo.her-ratio", "0.8"])
    exp, _ = train.parse(["--algo", "sac"])
    assert exp.shape == "cpu"  # --shape auto, resolved on this CPU machine, as config.json records it
