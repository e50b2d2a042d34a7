"""SIGINT and SIGTERM in every phase of a run: one line, exit 130 / 143, the run dir resumable
or reused, never a traceback nor a run that trains on to exit 0. The phases are hit exactly:
MSR_JAX_SIGNAL_AT makes the process signal itself as it enters the named one."""

import gc
import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from msr_jax.runner import signals

ROOT = Path(__file__).resolve().parents[1]
SAC = ["--algo", "sac", "--total-steps", "8000", "--algo.chunk-steps", "2000", "--algo.learning-starts", "500",
       "--no-progress", "--eval-episodes", "20", "--continuity-goals", "0", "--checkpoint-every", "1"]


def test_the_handler_raises_at_once_or_when_deferred_at_the_next_check():
    with signals.handled():
        with pytest.raises(signals.Interrupted) as e:
            signal.raise_signal(signal.SIGTERM)
        assert e.value.code == 143 and signals.received() == "SIGTERM"
    with signals.handled():
        assert signals.received() is None  # each run starts clean
        with signals.deferred():
            signal.raise_signal(signal.SIGINT)
            signal.raise_signal(signal.SIGTERM)  # the second changes nothing
        with pytest.raises(signals.Interrupted) as e:
            signals.check("what is left")
        assert (e.value.signame, e.value.code, e.value.note) == ("SIGINT", 130, "what is left")


def test_a_signal_whose_raise_is_swallowed_is_still_raised_at_the_next_check(capsys):
    def callback(_phase, _info):  # as JAX's _xla_gc_callback: what it raises, Python only reports
        signal.raise_signal(signal.SIGINT)

    with signals.handled():
        gc.callbacks.append(callback)
        try:
            gc.collect()
        finally:
            gc.callbacks.remove(callback)
        assert "Exception ignored" not in capsys.readouterr().err
        with pytest.raises(signals.Interrupted):
            signals.check()


# One process drives train.main through the phases, in one run dir, so that each interrupted
# run leaves it for the next: a fresh run takes a dir stopped before its first checkpoint, and
# --resume continues from what the one before saved. Last, `command()` (what `python train.py`
# runs) is stopped while it compiles: the process must end with 130 at once, not wait for XLA.
DRIVER = """
import contextlib, io, json, os, sys, threading
import train
from pathlib import Path
from msr_jax.runner.rundir import newest_checkpoint
run, sac = sys.argv[1], json.loads(sys.argv[2])
steps = [("importing", "SIGINT", sac), ("parsing the options", "SIGTERM", sac), ("building the env", "SIGINT", sac),
         ("preparing the run dir", "SIGINT", sac), ("compiling", "SIGTERM", sac),
         ("compiling", "SIGINT:swallowed", sac), ("training", "SIGTERM", sac), ("restoring", "SIGINT", ["--resume"]),
         ("evaluating", "SIGINT", ["--resume"]), ("writing results", "SIGTERM", ["--resume"]), ("", "", ["--resume"])]
out = []
for phase, sig, argv in steps:
    os.environ["MSR_JAX_SIGNAL_AT"] = f"{phase}:{sig}"
    argv = [*argv, run] if argv == ["--resume"] else [*argv, "--run-dir", run]
    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        try:
            train.main([*argv, "--no-progress"])
            code = 0
        except SystemExit as e:
            code = e.code
    out.append({"phase": phase, "code": code, "last": text.getvalue().splitlines()[-1],
                "checkpoint": newest_checkpoint(Path(run)), "summary": os.path.exists(run + "/summary.json")})
    for t in threading.enumerate():  # compilations a stopped run left going fill the cache for the next
        if t.name in ("chunk-compile", "evaluator-compile", "init"):
            t.join()
print(json.dumps(out), flush=True)
os.environ["MSR_JAX_SIGNAL_AT"] = "compiling:SIGINT"
sys.argv = ["train.py", *sac, "--run-dir", run + "-cmd"]
train.command()
"""


@pytest.mark.slow
def test_every_phase_stops_in_one_line_with_its_exit_code_and_leaves_the_run_dir_usable(tmp_path):
    run = str(tmp_path / "r")
    p = subprocess.run([sys.executable, "-c", DRIVER, run, json.dumps(SAC)], cwd=ROOT, capture_output=True,
                       text=True, timeout=900)
    assert p.returncode == 130, p.stderr[-3000:]
    assert "Traceback" not in p.stderr and "Exception ignored" not in p.stderr, p.stderr[-3000:]
    steps = json.loads(next(line for line in p.stdout.splitlines() if line.startswith("[{")))
    said = {s["phase"] or "none": (s["code"], s["last"], s["checkpoint"], s["summary"]) for s in steps[:5]}
    nothing = "nothing was written"
    assert said == {
        "importing": (130, f"SIGINT: stopped while importing; {nothing}", None, False),
        "parsing the options": (143, f"SIGTERM: stopped while parsing the options; {nothing}", None, False),
        "building the env": (130, f"SIGINT: stopped while building the env; {nothing}", None, False),
        "preparing the run dir": (130, f"SIGINT: stopped while preparing the run dir; {nothing}", None, False),
        "compiling": (143, f"SIGTERM: stopped while compiling, before the first checkpoint: nothing trained is "
                           f"kept; the same command starts over in {run} (or remove it)", None, False),
    }
    swallowed, training, restoring, evaluating, writing, last = steps[5:]
    # A SIGINT swallowed as JAX's gc callback swallows it: the run still stops before training.
    assert swallowed["code"] == 130 and swallowed["checkpoint"] is None and not swallowed["summary"]
    assert training == {"phase": "training", "code": 143, "checkpoint": 1, "summary": False,
                        "last": "SIGTERM: checkpoint saved at chunk 1/4; continue with: python train.py --resume "
                                f"{run}"}
    assert restoring == {"phase": "restoring", "code": 130, "checkpoint": 1, "summary": False,
                         "last": f"SIGINT: stopped while restoring the checkpoint; {run} is as it was: python train.py "
                                 f"--resume {run} continues"}
    assert evaluating == {"phase": "evaluating", "code": 130, "checkpoint": 4, "summary": False,
                          "last": "SIGINT: interrupted during the final evaluation; the trained state is saved: "
                                  f"python train.py --resume {run} evaluates it"}
    assert writing["code"] == 143 and writing["last"] == ("SIGTERM: interrupted while writing the results; the trained "
                                                          f"state is saved: python train.py --resume {run} evaluates "
                                                          "it again")
    assert last["code"] == 0 and last["summary"] and last["last"] == f"results in {run}/"
    rows = (Path(run) / "metrics.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["0", "1", "2", "3"]
    # `python train.py` stopped while compiling: its line, then the process ends with 130.
    assert p.stdout.splitlines()[-1] == (f"SIGINT: stopped while compiling, before the first checkpoint: nothing "
                                         f"trained is kept; the same command starts over in {run}-cmd (or remove it)")


def test_ctrl_c_while_the_command_imports_is_one_line_and_130(tmp_path):
    p = subprocess.run([sys.executable, str(ROOT / "train.py"), "--run-dir", str(tmp_path / "r")], cwd=ROOT,
                       capture_output=True, text=True, timeout=300,
                       env={**__import__("os").environ, signals.HOOK: "importing:SIGINT"})
    assert (p.returncode, p.stdout, p.stderr) == (130, "SIGINT: stopped while importing; nothing was written\n", "")
    assert not (tmp_path / "r").exists()


def test_the_phase_a_signal_names_is_the_one_last_shown(tmp_path, monkeypatch):
    """From the moment a progress line names a phase ("compiling: ..."), an interruption names it
    too: a Ctrl-C an instant after the line is never said as the phase before it."""
    import train
    from msr_jax.runner import progress

    seen = []
    show = progress.Reporter.phase

    def phase(self, name, *args, **kwargs):
        show(self, name, *args, **kwargs)
        seen.append((name, signals.current_phase()))

    monkeypatch.setattr(progress.Reporter, "phase", phase)
    with signals.handled():
        train.main([*SAC, "--run-dir", str(tmp_path / "r"), "--log", "none"])
    assert [name for name, _ in seen] == ["compiling", "training", "evaluating", "writing results"]
    assert all(name == named for name, named in seen), seen


# A command's process: `main` ends, its exit handlers and non-daemon threads finish, its output
# is flushed, and then it is gone, without the teardown that finalises every object still alive
# (the same script run plainly does finalise it, so the check can tell the two apart).
LEAVER = """
import atexit, sys, threading, time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from msr_jax.runner import signals
out, code, plain = Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3] == "plain"
class Finalised:
    def __del__(self):
        (out / "finalised").write_text("")
kept, pools = Finalised(), []
def main():
    atexit.register(lambda: (out / "atexit").write_text(""))
    threading.Thread(target=lambda: (time.sleep(0.3), (out / "thread").write_text(""))).start()
    pools.append(ThreadPoolExecutor(1))  # kept, never shut down: its idle worker must not hold the exit
    pools[0].submit(lambda: None)
    print("unflushed", end="")
    if code:
        raise SystemExit(code)
main() if plain else signals.as_process(main)
"""


@pytest.mark.parametrize("code", [0, 3])
def test_a_command_leaves_after_its_exit_handlers_without_the_interpreters_teardown(tmp_path, code):
    runs = {}
    for how in ("plain", "command"):
        out = tmp_path / how
        out.mkdir()
        p = subprocess.run([sys.executable, "-c", LEAVER, str(out), str(code), how], capture_output=True, text=True,
                           timeout=60)
        runs[how] = p.returncode, p.stdout, sorted(f.name for f in out.iterdir())
    assert runs["plain"] == (code, "unflushed", ["atexit", "finalised", "thread"])
    assert runs["command"] == (code, "unflushed", ["atexit", "thread"])
