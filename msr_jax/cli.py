"""Train a goal-conditioned agent (GC-SAC, HER or GC-PPO), with or without MSR, and evaluate it.

    python train.py                       # HER on `point`, a minute on a CPU
    python train.py --algo ppo --task point --msr --num-seeds 4
    python train.py --algo sac --preset paper --algo.batch-size 512

--algo, --task, --preset and --shape choose the defaults of every --algo.* option
(the preset's hyper-parameters, msr_jax/presets.py; the fast preset is shaped for
a CPU or for an accelerator, from JAX's backend unless --shape says); options
given on the command line change them. Everything goes to --run-dir: config.json, metrics.csv (one
row per chunk), summary.json (success rate, J, continuity, speed), params.msgpack.
Installed with the package, `msr-train` is this same command line.
"""

# No `from __future__ import annotations`: `options()` builds the options' class in a function,
# its annotations evaluated there, so that importing this module loads neither tyro nor JAX
# (a command puts its signal handler in place before they load).
import argparse
import dataclasses
import functools
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Optional

from msr_jax.runner import signals

ALGO = Literal["sac", "her", "ppo"]


@functools.cache
def options():
    """`Train`, the command line's options (tyro parses it; `exp` is the Experiment)."""
    import tyro

    from msr_jax import experiment as ex

    @dataclass(frozen=True)
    class Train:
        algorithm: Annotated[ALGO, tyro.conf.arg(name="algo")] = "her"
        """GC-SAC, HER (SAC + hindsight relabelling) or GC-PPO; picks the --algo.* defaults."""
        msr: bool = False
        """Add the MSR regulariser (the paper's MSR-* rows); the same as --algo.msr.enabled."""
        total_steps: Optional[int] = None
        """Env steps per seed; the same as --algo.total-steps."""
        num_envs: Optional[int] = None
        """Parallel envs per seed; the same as --algo.num-envs."""
        resume: Optional[str] = None
        """Continue the run in this dir from its latest checkpoint, with its own config."""
        exp: Annotated[ex.Experiment, tyro.conf.arg(name="")] = ex.Experiment()

        def experiment(self) -> ex.Experiment:
            exp = self.exp.with_msr(enabled=True) if self.msr else self.exp
            exp = exp if self.num_envs is None else exp.with_num_envs(self.num_envs)
            return exp if self.total_steps is None else exp.with_algo(total_steps=self.total_steps)

    return Train


def __getattr__(name: str):
    if name == "Train":  # as `from msr_jax.cli import Train` always gave it
        return options()
    raise AttributeError(f"module 'msr_jax.cli' has no attribute {name!r}")


class _FirstPass(argparse.ArgumentParser):
    """The options that pick the defaults, read before tyro; a bad one is a one-line ValueError."""

    def error(self, message):
        raise ValueError(message)


def _defaults(argv):
    """The `Train` whose values --algo, --task, --preset, --shape, --backend, --msr and --resume
    make the defaults of the rest."""
    from msr_jax import config_json
    from msr_jax import experiment as ex

    Train = options()
    p = _FirstPass(add_help=False, allow_abbrev=False)
    for flag in ("--algo", "--task", "--preset", "--shape", "--backend", "--resume"):
        p.add_argument(flag)
    p.add_argument("--msr", action="store_true")
    a, _ = p.parse_known_args(argv)
    if a.resume is not None:
        exp = config_json.load(a.resume, for_resume=True)
        return Train(algorithm=exp.algo_name, resume=a.resume,
                     exp=exp.with_run(run_dir=a.resume, overwrite=False, progress=True))
    exp = ex.Experiment.from_preset(a.algo or "her", a.task or "point", a.preset or "fast", msr=a.msr,
                                    backend=a.backend or "auto", shape=a.shape or "auto")
    # --help shows --shape's default as auto, not what it resolved to here (`parse` resolves it again)
    return Train(algorithm=exp.algo_name, msr=a.msr, exp=exp if a.shape else dataclasses.replace(exp, shape="auto"))


def _tyro_cli(default, argv):
    """tyro's parse of `Train` from `default`: one-line errors, --help laid out (`tyro_parse`)."""
    from msr_jax import tyro_parse

    return tyro_parse.parse(options(), argv, description=__doc__, default=default)


def parse(argv) -> "tuple[Experiment, bool]":  # noqa: F821 - msr_jax.experiment's, loaded here on use
    """(the experiment, whether it resumes); ValueError in one line on bad input."""
    from msr_jax import experiment as ex
    from msr_jax.runner import devices

    default = _defaults(argv)
    cli = _tyro_cli(default, argv)
    exp = cli.experiment()
    if cli.resume is None:
        if exp.shape == "auto":  # the shape the defaults were built in, recorded in config.json
            exp = dataclasses.replace(exp, shape=devices.shape_for("auto"))
        ex.refuse_unread(default.exp, exp, ex.typed_fields(argv, exp))
        return exp, False
    if cli.algorithm != default.algorithm:
        raise ValueError(f"--resume {cli.resume}: the run is {default.algorithm}, not {cli.algorithm}")
    return ex.resumed(default.exp, exp), True


def _fail(err, code: int):
    print(f"error: {err}", file=sys.stderr)
    raise SystemExit(code)


def main(argv=None) -> dict:
    """Parse, train, evaluate: the summary. Bad input is one line and SystemExit(2); a
    SIGINT or SIGTERM at any point one line and SystemExit(130 / 143)."""
    with signals.handled():
        try:
            return _main(sys.argv[1:] if argv is None else list(argv))
        except signals.Interrupted as sig:  # before the run loop took over (it says its own line)
            print(f"{sig.signame}: {sig.note or 'stopped while ' + signals.current_phase() + '; nothing was written'}")
            raise SystemExit(sig.code) from None


def _main(argv: list) -> dict:
    signals.phase("importing")
    import envs

    envs.setup()  # the XLA:CPU flags, before anything starts a JAX backend
    from msr_jax import config_json
    from msr_jax import experiment as ex
    from msr_jax.runner import compile_cache, distributed
    from msr_jax.runner.checkpoint import CheckpointError
    from msr_jax.runner.config import Sweep
    from msr_jax.runner.devices import check_devices
    from msr_jax.runner.loop import TrainingDiverged, run
    from msr_jax.runner.rundir import RunIOError, newest_checkpoint, open_run_dir, refuse_shorter

    signals.check()
    signals.phase("parsing the options")
    try:
        distributed.initialize()  # several processes, where a launcher started them (before JAX starts)
        exp, resume = parse(argv)
        compile_cache.enable(exp.run.compile_cache)
        check_devices(exp.run.devices)
        if exp.run.run_dir is None:
            exp = exp.with_run(run_dir=f"runs/{exp.name}-{time.strftime('%Y%m%d-%H%M%S')}")
        signals.check()
        signals.phase("building the env")
        agent, env = ex.build(exp)
    except (ValueError, TypeError) as err:
        _fail(err, 2)
    lock = None
    try:
        signals.check()
        signals.phase("preparing the run dir")
        if resume:  # before anything compiles
            refuse_shorter(exp.run.run_dir, agent, newest_checkpoint(Path(exp.run.run_dir)))
        # refused if another run holds it; process 0 of several holds it for all
        lock = open_run_dir(exp.run.run_dir, exp.run.overwrite, resume) if distributed.is_main() else None
        if distributed.is_main():
            print(ex.describe(exp, agent))
        signals.check()
        # A reproduce run dir resumed here keeps its record and its rows (a row beside its twin,
        # an ablation's values): each reported apart, as reproduce does.
        made_by = _reproduce_record(exp.run.run_dir) if resume else {}
        sweep = Sweep(msr_hp=exp.msr_hparams(env.spec), **_layout(made_by))
        config = config_json.to_json(exp, **made_by)
        return run(agent, env, exp.run, config=config, resume=resume, lock=lock, sweep=sweep)
    except signals.Interrupted as sig:
        sig.note = sig.note or (_untouched(exp.run.run_dir, resume) if lock is not None else None)
        raise
    except (TrainingDiverged, CheckpointError, RunIOError) as err:
        _fail(err, 1)
    except (ValueError, TypeError) as err:  # the run dir, or found once it is read
        _fail(err, 2)
    finally:
        if lock is not None:
            lock.release()
        env.close()


def _reproduce_record(run_dir: str) -> dict:
    """{"reproduce": ...} of a reproduce run dir's config.json (what reproduce compares on a rerun);
    {} for train.py's."""
    import json

    saved = json.loads((Path(run_dir) / "config.json").read_text())  # `parse` has read it already
    return {"reproduce": saved["reproduce"]} if isinstance(saved.get("reproduce"), dict) else {}


def _layout(made_by: dict) -> dict:
    from msr_jax import plan

    return plan.layout(made_by["reproduce"]) if made_by else {}


def _untouched(run_dir: str, resume: bool) -> str:
    if resume:
        return f"stopped before the run resumed; {run_dir} is as it was: python train.py --resume {run_dir} continues"
    return f"stopped before the run started; {run_dir} holds nothing yet (the same command starts there)"


def command() -> None:
    """`python train.py` and `msr-train`: `main` as a process, exit status 0 (not the summary
    it returns); see `signals.as_process` for how it ends."""
    signals.as_process(main)


train_command = command  # the console command's name in pyproject.toml


def reproduce_command() -> None:
    """`msr-reproduce`: `python -m msr_jax.reproduce` as a console command."""
    from msr_jax import reproduce

    signals.as_process(reproduce.main)
