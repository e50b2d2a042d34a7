"""config.json read back for --resume: every field the run's own, or a one-line refusal naming
the file and the field; never today's default in place of a missing value."""

import copy
import json
from pathlib import Path

import pytest

from msr_jax import config_json as ex

ROOT = Path(__file__).resolve().parents[1]
# Written by this package's to_json when the field checks came: every later field must be listed
# in config_json.ADDED (with what its absence means), or this file stops loading. Never rewrite it.
V2 = json.loads((ROOT / "tests" / "data" / "v2-config.json").read_text())


def _within(small, big) -> bool:
    if isinstance(small, dict):
        return isinstance(big, dict) and all(k in big and _within(v, big[k]) for k, v in small.items())
    return small == big


def test_a_config_json_of_every_version_written_so_far_loads_with_its_own_values():
    assert _within(V2, json.loads(json.dumps(ex.to_json(ex.from_json(V2)))))
    v1 = ex.load(ROOT / "tests" / "data" / "v1-run")
    assert v1.shape == "cpu" and v1.algo.total_steps == 4000 and v1.run.eval_episodes == 10


@pytest.mark.parametrize("path", [("experiment", "algo", "total_steps"), ("experiment", "run", "num_seeds"),
                                  ("experiment", "algo", "msr", "beta"), ("experiment", "task")])
def test_a_field_missing_from_config_json_is_refused_naming_it(path):
    data = copy.deepcopy(V2)
    node = data
    for key in path[:-1]:
        node = node[key]
    del node[path[-1]]
    with pytest.raises(ValueError) as err:
        ex.from_json(data)
    assert str(err.value) == f"{'.'.join(path)}: missing (a resumed run takes its own value, never a default)"


@pytest.mark.parametrize("path,value,said", [
    (("experiment", "algo", "total_steps"), 24000.0, "must be an integer, got 24000.0"),
    (("experiment", "algo", "hidden"), [64, "x"], None),
    (("experiment", "run", "progress"), "yes", "must be true or false, got 'yes'"),
    (("experiment", "preset"), "slow", "must be one of 'fast', 'paper', got 'slow'"),
    (("experiment", "algo", "lr"), "1e-3" * 100, "must be a number, got '1e-31e-31e-3"),
])
def test_a_field_of_the_wrong_type_is_refused_naming_it(path, value, said):
    data = copy.deepcopy(V2)
    node = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    with pytest.raises(ValueError) as err:
        ex.from_json(data)
    where = ".".join(path) + ("[1]" if path[-1] == "hidden" else "")
    assert str(err.value).startswith(f"{where}: {said or 'must be an integer'}") and len(str(err.value)) < 200


@pytest.mark.parametrize("version,said", [
    ("2", "version: must be an integer, got '2'"),
    (3, "version: 3 is newer than this msr-jax's (2); resume it with a newer one"),
    (0, "version: 0 was never written"),
    (None, "version: must be an integer, got None"),
])
def test_a_version_that_is_not_one_this_package_wrote_is_said_as_it_is(version, said):
    with pytest.raises(ValueError, match="^" + said.replace("(", r"\(").replace(")", r"\)")):
        ex.from_json({**V2, "version": version})
    no_version = {k: v for k, v in V2.items() if k != "version"}
    with pytest.raises(ValueError, match=r'^version: missing \(and no "args"'):
        ex.from_json(no_version)


def test_resume_refuses_a_bad_config_json_in_one_line_naming_the_file(tmp_path, capsys):
    import train

    run = tmp_path / "r"
    (run / "checkpoints").mkdir(parents=True)
    data = copy.deepcopy(V2)
    del data["experiment"]["algo"]["total_steps"]
    (run / "config.json").write_text(json.dumps(data))
    with pytest.raises(SystemExit) as e:
        train.main(["--resume", str(run), "--no-progress"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err == (f"error: {run / 'config.json'}: experiment.algo.total_steps: missing (a "
                                         "resumed run takes its own value, never a default)\n")
    (run / "config.json").unlink()
    (run / "config.json").mkdir()
    with pytest.raises(SystemExit) as e:
        train.main(["--resume", str(run), "--no-progress"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err == f"error: {run / 'config.json'}: cannot be read (Is a directory)\n"
