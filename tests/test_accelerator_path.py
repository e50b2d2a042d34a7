"""The accelerator's code path, run on this CPU: `--shape accelerator` takes every default a GPU
takes (MJX physics, the worst-case search, the evaluation's batch, the preset's envs, updates and
batch), and only the sizes are shrunk here. Each family of task and each algorithm trains a few
chunks so and goes through the whole final evaluation, the worst-case search included, to
summary.json: point and vvc here; reach and push in `test_gpu_sh.py`'s dry runs of the GPU steps,
which share their compiled programs (`default-runs`: the README's `python train.py --algo
ppo|her|her --msr --task reach`; `reach-table`: GC-SAC on reach; `push-table`: MSR-HER on push)."""

import json

import pytest

import train
from msr_jax.runner.devices import DEVICE_DEFAULTS

ACCELERATOR = DEVICE_DEFAULTS["accelerator"]
# Sizes only: episodes, goals and rollout batch of the evaluation; the search keeps its steps.
EVAL = ["--eval-episodes", "4", "--continuity-goals", "2", "--eval-batch", "8", "--log", "none", "--no-progress"]
CASES = {
    "point-sac": ["--algo", "sac", "--task", "point", "--num-envs", "4", "--algo.chunk-steps", "800",
                  "--total-steps", "1600", "--algo.learning-starts", "800", "--algo.batch-size", "256"],
    "vvc-ppo": ["--algo", "ppo", "--task", "vvc", "--num-envs", "4", "--algo.n-steps", "32",
                "--algo.minibatch-size", "64", "--algo.chunk-steps", "128", "--total-steps", "256",
                "--continuity-goals", "1", "--continuity-grid", "3"],  # 3 × 3 grids: the host pool's episodes
}
# Episodes the evaluation plans per seed, worked out by hand: the episodes, then per achievable goal
# one to find it and, per grid multiplier, the grid's cells, the worst-case neighbour's episode and
# (point: the return attack) the attack's.
PLANNED = {"point-sac": 4 + 2 * (1 + 1 * (11**2 + 1 + 1)), "vvc-ppo": 4 + 1 * (1 + 3 * (3**2 + 1))}


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_the_accelerator_shape_trains_and_evaluates_with_the_worst_case_search(tmp_path, case, capsys):
    run_dir = tmp_path / "run"
    train.main(["--shape", "accelerator", *EVAL, *CASES[case], "--run-dir", str(run_dir)])
    summary = json.loads((run_dir / "summary.json").read_text())
    assert f"(up to {PLANNED[case]:,} episodes of" in capsys.readouterr().out
    assert summary["continuity_grid"] == (3 if case == "vvc-ppo" else 11)
    experiment = json.loads((run_dir / "config.json").read_text())["experiment"]
    assert experiment["shape"] == "accelerator" and experiment["run"]["eval_batch"] == 8
    assert summary["worst_case_steps"] == ACCELERATOR.worst_case_steps > 0
    assert summary["eval_timings"]["worst_case_s"] > 0  # the search ran, compiled and all
    for key in ("kl_worst", "return_gap_worst", "worst_adjacent_success_rate"):  # vvc's per multiplier: _x0.01 ...
        assert key in summary or f"{key}_x1" in summary, key
    # The return attack: on point, whose episode jax.grad goes through; not on the host simulator.
    assert summary["return_attack"] == (experiment["task"] == "point")
    if summary.get("num_achievable", 0) > 0:  # the search's numbers: the worst neighbour beats the grid's mean
        assert summary["kl_worst"] >= summary["kl_adjacent"] and 0.0 <= summary["worst_adjacent_success_rate"] <= 1
