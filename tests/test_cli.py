"""train.py fails fast, in one line, on bad input, and never overwrites a run."""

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


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["--algo", "dqn"], "algo"),
        (["--task", "moon"], "unknown task"),
        (["--preset", "slow"], "preset"),
        (["--bogus-option", "1"], "bogus"),
        (["--algo.batch-size", "0"], "batch_size"),
        (["--algo.nonsense", "3"], "nonsense"),
        (["--algo.batch-size", "abc"], "batch-size"),
        (["--msr", "--algo.msr.num-perturbations", "0"], "num_perturbations"),
        (["--msr", "--algo.msr.beta", "-1"], "beta"),
        (["--msr", "--algo.msr.strength", "-0.5"], "strength"),
        (["--msr", "--algo.msr.epsilon", "0.1", "0.1", "0.1"], "epsilon"),
        (["--msr", "--algo.msr.epsilon", "-0.1"], "epsilon"),
        (["--num-seeds", "0"], "num_seeds"),
        (["--total-steps", "-5"], "total_steps"),
        (["--algo.batch-size", "300000"], "batch_size"),
        (["--algo", "ppo", "--algo.minibatch-size", "1000"], "minibatch_size"),
        (["--time-budget", "0"], "time-budget"),
    ],
)
def test_invalid_options_fail_before_compiling_with_a_reason(tmp_path, argv, needle):
    p, _ = _cli(*argv, "--run-dir", str(tmp_path / "r"))
    assert p.returncode == 2, p.stdout + p.stderr
    assert needle in p.stderr
    assert "Traceback" not in p.stderr
    assert not (tmp_path / "r" / "metrics.csv").exists()  # nothing was trained


def test_a_run_dir_holding_a_run_is_not_overwritten(tmp_path):
    run = tmp_path / "r"
    run.mkdir()
    (run / "summary.json").write_text("{}")
    p, _ = _cli("--run-dir", str(run))
    assert p.returncode == 2 and "already holds a run" in p.stderr
    assert (run / "summary.json").read_text() == "{}"
