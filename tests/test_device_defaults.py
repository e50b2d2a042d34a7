"""Every default that depends on the device is chosen by the shape, in one place, and
docs/devices.md's table says what the code does; `--shape accelerator` takes all of them on a CPU."""

import re
from pathlib import Path

import pytest

import train
from envs.panda.host import host_call_for
from envs.panda.sim import resolve_backend
from envs.registry import TASKS
from msr_jax.experiment import Experiment
from msr_jax.runner.devices import DEVICE_DEFAULTS, device_defaults, shape_for

DOC = Path(__file__).resolve().parents[1] / "docs" / "devices.md"
PLATFORM = {"cpu": "cpu", "accelerator": "gpu"}


def _table() -> dict[str, tuple[str, str]]:
    """key -> (CPU shape, accelerator shape) of the table under "Defaults that depend on the device"."""
    text = DOC.read_text().split("## Defaults that depend on the device", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in text.splitlines():
        m = re.match(r"\| `([\w.]+)` \|[^|]+\|([^|]+)\|([^|]+)\|", line)
        if m:
            rows[m[1]] = (m[2].strip().replace(",", ""), m[3].strip().replace(",", ""))
    return rows


def _code(key: str, shape: str) -> str:
    """The value the code takes for `key` in `shape`, written as the table writes it (no commas)."""
    platform = PLATFORM[shape]
    if key == "shape":
        return "JAX backend cpu" if shape == "cpu" else "any other backend"
    if key in ("panda_backend", "worst_case_steps", "eval_batch", "eval_compile"):
        return str(getattr(DEVICE_DEFAULTS[shape], key))
    if key in ("ppo.panda", "sac.panda"):
        fields = (("num_envs", "n_steps", "minibatch_size", "chunk_steps") if key == "ppo.panda" else
                  ("num_envs", "updates_per_step", "batch_size", "learning_starts", "chunk_steps"))
        reach, push = (tuple(getattr(Experiment.from_preset(key[:3], t, shape=shape).algo, f) for f in fields)
                       for t in ("reach", "push"))
        assert reach == push, key  # one row for both tasks
        return " ".join(str(v) for v in reach)
    if key == "sac.vvc":
        values = {Experiment.from_preset(a, "vvc", shape=shape).algo.updates_per_step for a in ("sac", "her")}
        assert len(values) == 1
        return str(values.pop())
    if key.endswith(".total_steps"):
        algo = key.split(".")[0]
        return " / ".join(str(Experiment.from_preset(algo, t, shape=shape).algo.total_steps) for t in ("reach", "push"))
    if key.startswith("msr."):
        values = {str(getattr(Experiment.from_preset(a, t, shape=shape, msr=True).algo.msr, key[4:]))
                  for a in ("sac", "her") for t in ("reach", "push")}
        assert len(values) == 1, (key, values)
        return values.pop()
    if key == "host_call":
        return host_call_for(platform)
    if key == "eval_size":
        sizes = {TASKS[t].eval_size for t in TASKS if t != "vvc"}
        assert len(sizes) == 1 and TASKS["vvc"].eval_size == (100, 2)
        return " ".join(map(str, sizes.pop()))
    raise AssertionError(f"docs/devices.md: no code for the row `{key}`")


def test_the_devices_table_matches_the_code():
    table = _table()
    assert {"shape", "panda_backend", "worst_case_steps", "eval_batch", "eval_compile", "ppo.panda", "sac.panda",
            "msr.batch_fraction", "host_call"} <= set(table)
    for key, written in table.items():
        assert written == (_code(key, "cpu"), _code(key, "accelerator")), key


def test_the_shape_follows_the_backend_and_the_envs_auto_agrees():
    assert (shape_for("auto", "cpu"), shape_for("auto", "gpu"), shape_for("auto", "tpu")) == (
        "cpu", "accelerator", "accelerator")
    assert device_defaults("cpu") == DEVICE_DEFAULTS["cpu"]
    # make_env's own "auto" (a library caller without a shape) is this machine's shape's choice.
    assert resolve_backend("auto") == device_defaults("auto").panda_backend


@pytest.mark.parametrize("shape", ["cpu", "accelerator"])
def test_the_command_line_takes_every_default_of_the_shape_asked_for(shape):
    exp, _ = train.parse(["--algo", "her", "--task", "reach", "--msr", "--shape", shape])
    d = DEVICE_DEFAULTS[shape]
    assert exp.shape == shape and exp.physics == d.panda_backend
    assert (exp.run.worst_case_steps, exp.run.eval_batch) == (d.worst_case_steps, d.eval_batch)
    assert exp.run.eval_compile == d.eval_compile
    assert exp.algo.num_envs == (512 if shape == "accelerator" else 16)
    # a size given on the command line wins; the rest stays the shape's
    exp, _ = train.parse(["--algo", "ppo", "--task", "push", "--shape", shape, "--eval-batch", "8",
                          "--num-envs", "8"])
    assert (exp.run.eval_batch, exp.algo.num_envs, exp.run.worst_case_steps) == (8, 8, d.worst_case_steps)
    assert exp.physics == d.panda_backend
    assert train.parse(["--algo", "ppo", "--task", "push", "--shape", shape, "--backend", "mjx"])[0].physics == "mjx"


@pytest.mark.parametrize("when", ["with-chunk", "after-lower", "after-chunk"])
def test_the_evaluation_compiles_beside_the_chunk_or_after_it(when, tmp_path, monkeypatch):
    """--eval-compile with-chunk (the CPU's) starts the evaluation's compilation with the chunk's;
    after-lower once the chunk is lowered, beside its XLA compilation; after-chunk (the
    accelerator's) once the chunk's has finished, while training runs."""
    from msr_jax.eval.evaluator import Evaluator
    from msr_jax.runner import background

    events, result, start, init = [], background.Compiling.result, Evaluator.compile_in_background, \
        background.Compiling.__init__

    class Recorded:  # the chunk's jit, its lowering recorded
        def __init__(self, jitted):
            self.jitted = jitted

        def lower(self, *args):
            out = self.jitted.lower(*args)
            events.append("chunk lowered")
            return out

    def chunk_done(self):
        out = result(self)
        events.append("chunk compiled")
        return out

    def eval_starts(self, params):
        events.append("evaluation compiles")
        return start(self, params)

    monkeypatch.setattr(background.Compiling, "__init__", lambda self, jitted, *a, **k: init(self, Recorded(jitted),
                                                                                             *a, **k))
    monkeypatch.setattr(background.Compiling, "result", chunk_done)
    monkeypatch.setattr(Evaluator, "compile_in_background", eval_starts)
    out = train.main(["--task", "point", "--total-steps", "2000", "--algo.chunk-steps", "1000", "--eval-episodes",
                      "4", "--continuity-goals", "0", "--no-progress", "--log", "none", "--eval-compile", when,
                      "--run-dir", str(tmp_path / "r")])
    assert out["summary"]["steps"] == 2000
    assert sorted(events) == ["chunk compiled", "chunk lowered", "evaluation compiles"]
    at = {event: events.index(event) for event in events}
    if when == "with-chunk":
        assert at["evaluation compiles"] < at["chunk compiled"]
    elif when == "after-lower":
        assert at["chunk lowered"] < at["evaluation compiles"] < at["chunk compiled"]
    else:
        assert at["chunk compiled"] < at["evaluation compiles"]
