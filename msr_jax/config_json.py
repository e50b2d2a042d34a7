"""A run dir's config.json: what it holds, and the typed decoder that reads it back.

`to_json(exp)` writes the `Experiment` with a version field; `from_json` / `load` read it back
(runs written before the version field included), every field checked against its type, and
a field missing from an older file refused unless `ADDED` says what its absence means.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import Literal, Union

from msr_jax.agents.ppo import PPOConfig
from msr_jax.agents.sac import SACConfig
from msr_jax.experiment import ALGOS, Experiment
from msr_jax.runner.config import RunConfig
from msr_jax.runner.jsonable import to_jsonable

CONFIG_VERSION = 2


def to_json(exp: Experiment, **extra) -> dict:
    """What a run dir's config.json holds; "msr_jax_version" is the package's that wrote it
    (`from_json` ignores it: config.json files without it load as before)."""
    from msr_jax import __version__

    return {"version": CONFIG_VERSION, "msr_jax_version": __version__, "algo": exp.algo_name,
            "experiment": to_jsonable(exp), **to_jsonable(extra)}


# Fields added since config.json got its version, with what a file written before them means:
# the value the code then behaved as (None: the field's default, chosen to keep that behaviour).
# Any other field missing from a config.json is refused, never filled in with today's default.
ADDED = {"shape": "cpu", "vvc": None, "vvc.timeout": None, "vvc.relabel": None, "vvc.goal_input": None,
         "algo.use_sde": None, "algo.msr.widen_goal_box": None, "algo.msr.precision": None,
         "run.kl_direction": None, "run.target_success": None, "run.devices": None, "run.log": None,
         "run.compile_cache": None, "sweep": None, "algo.msr.batch_fraction": 1.0, "algo.msr.sampler": None,
         "algo.msr.adversarial_steps": None, "run.worst_case_steps": None, "run.worst_case_restarts": None,
         "run.final_policy": None, "run.return_attack": None, "run.eval_batch": None,
         "run.eval_compile": None, "run.continuity_grid": 11}


_PLURAL = {bool: "true or false values", int: "integers", float: "numbers", str: "strings"}


def _describe(hint) -> str:
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if typing.get_origin(hint) is Literal:
        return "one of " + ", ".join(map(repr, args))
    if typing.get_origin(hint) in (Union, types.UnionType):
        return " or ".join(map(_describe, args)) + (" or null" if type(None) in typing.get_args(hint) else "")
    if typing.get_origin(hint) is tuple:
        return "a list of " + _PLURAL.get(args[0], f"{_describe(args[0])} values")
    if dataclasses.is_dataclass(hint):
        return f"a {hint.__name__} mapping"
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(hint, str(hint))


def _shown(v) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def _value(hint, v, where: str, rel: str):
    """`v` read as `hint` (a list as a tuple, an integer as a float where a number is asked);
    ValueError naming the field `where` if it is not one."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if dataclasses.is_dataclass(hint):
        if isinstance(v, hint):
            return v
        if isinstance(v, dict):
            return _dataclass_from(hint, v, where + ".", rel + ".")
    elif origin in (Union, types.UnionType):
        if v is None and type(None) in args:
            return None
        for a in args:
            try:
                return _value(a, v, where, rel)
            except ValueError:
                continue
    elif origin is Literal:
        if v in args:
            return v
    elif origin is tuple:
        if isinstance(v, (list, tuple)):
            return tuple(_value(args[0], x, f"{where}[{i}]", rel) for i, x in enumerate(v))
    elif hint is float:
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            return float(v)
    elif hint is int:
        if isinstance(v, int) and not isinstance(v, bool):
            return v
    elif hint in (bool, str) and isinstance(v, hint):
        return v
    raise ValueError(f"{where}: must be {_describe(hint)}, got {_shown(v)}")


def _dataclass_from(cls, data, where: str, rel: str = "", given: dict | None = None):
    """`cls` from its JSON dict, every field checked against its type; `given` holds fields
    already built. A missing field is refused unless `ADDED` says what its absence means."""
    if not isinstance(data, dict):
        raise ValueError(f"{where[:-1]}: must be a mapping, got {_shown(data)}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"{where}{sorted(unknown)[0]}: not a field of {cls.__name__}")
    kwargs = dict(given or {})
    for name in (f.name for f in dataclasses.fields(cls) if f.name not in kwargs):
        if name in data:
            kwargs[name] = _value(hints[name], data[name], where + name, rel + name)
        elif rel + name not in ADDED:
            raise ValueError(f"{where}{name}: missing (a resumed run takes its own value, never a default)")
        elif ADDED[rel + name] is not None:
            kwargs[name] = ADDED[rel + name]
    return cls(**kwargs)


def _algo_from(name, data: dict, where: str):
    if name not in ALGOS:
        raise ValueError(f"algo: must be one of {', '.join(ALGOS)}, got {_shown(name)}")
    cfg = _dataclass_from(PPOConfig if name == "ppo" else SACConfig, data, where, "algo.")
    if name != "ppo" and cfg.her != (name == "her"):  # both say which of GC-SAC and HER the run is
        raise ValueError(f"algo: {name!r} contradicts {where}her = {str(cfg.her).lower()} (a run is one of "
                         "them; config.json was edited)")
    return cfg


def _version(data: dict) -> int:
    """config.json's format: 1 (train.py's flat flags, before the field) or CONFIG_VERSION."""
    if "version" not in data:
        if "args" not in data:
            raise ValueError("version: missing (and no \"args\", so not a config.json from before versions)")
        return 1
    v = data["version"]
    if not isinstance(v, int) or isinstance(v, bool):
        raise ValueError(f"version: must be an integer, got {_shown(v)}")
    if v > CONFIG_VERSION:
        raise ValueError(f"version: {v} is newer than this msr-jax's ({CONFIG_VERSION}); resume it with a newer one")
    if v != CONFIG_VERSION:
        raise ValueError(f"version: {v} was never written (this msr-jax reads 1, with no field, and {CONFIG_VERSION})")
    return v


def _from_v1(data: dict) -> Experiment:
    """train.py's flat flags ("args") beside the algorithm config ("algo_config")."""
    args = data["args"]
    if not isinstance(args, dict):
        raise ValueError(f"args: must be a mapping, got {_shown(args)}")
    for name in ("algo", "task", "backend", "preset"):
        if name not in args:
            raise ValueError(f"args.{name}: missing (a resumed run takes its own value, never a default)")
    if "algo_config" not in data:
        raise ValueError("algo_config: missing (a resumed run takes its own value, never a default)")
    run_fields = {f.name for f in dataclasses.fields(RunConfig)}
    run = _dataclass_from(RunConfig, {k: v for k, v in args.items() if k in run_fields}, "args.", "run.")
    return _dataclass_from(Experiment, {k: args[k] for k in ("task", "backend", "preset")}, "args.",
                           given={"algo": _algo_from(args["algo"], data["algo_config"], "algo_config."), "run": run})


def from_json(data: dict) -> Experiment:
    """The Experiment of a config.json (any version written so far); ValueError naming the
    field that is missing or of the wrong type."""
    if not isinstance(data, dict):
        raise ValueError(f"must be a JSON mapping, got {_shown(data)}")
    if _version(data) == 1:
        return _from_v1(data)
    for name in ("algo", "experiment"):
        if name not in data:
            raise ValueError(f"{name}: missing (a resumed run takes its own value, never a default)")
    e = data["experiment"]
    if not isinstance(e, dict) or "algo" not in e:
        raise ValueError("experiment.algo: missing (a resumed run takes its own value, never a default)")
    algo = _algo_from(data["algo"], e["algo"], "experiment.algo.")
    return _dataclass_from(Experiment, {k: v for k, v in e.items() if k != "algo"}, "experiment.",
                           given={"algo": algo})


def load(run_dir: str | Path, for_resume: bool = False) -> Experiment:
    """The Experiment a run dir was started with; ValueError in one line naming config.json
    and the field if it cannot be read (`for_resume`: nor a checkpoint to continue from)."""
    if not str(run_dir).strip():
        raise ValueError("--resume: must name a run dir, got an empty path")
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise ValueError(f"--resume {run_dir}: no run there (missing {path})")
    if for_resume and not (Path(run_dir) / "checkpoints").is_dir():
        raise ValueError(f"--resume {run_dir}: the run has no checkpoints to continue from")
    try:
        data = json.loads(path.read_text())
    except OSError as err:
        raise ValueError(f"{path}: cannot be read ({err.strerror or type(err).__name__})") from None
    except ValueError as err:
        raise ValueError(f"{path}: not JSON ({err})") from None
    try:
        return from_json(data)
    except (ValueError, TypeError) as err:
        raise ValueError(f"{path}: {err}") from None
