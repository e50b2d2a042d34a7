"""End to end on `point`: every row of the paper's table learns, through train.py."""

import json

import pytest

import train

ROWS = [("sac", False), ("sac", True), ("her", False), ("her", True), ("ppo", False), ("ppo", True)]


# SAC and HER pass 0.98 deterministic success on `point` by 16k steps (of the preset's 40k).
SHORT = {"sac": ["--total-steps", "24000"], "her": ["--total-steps", "24000"], "ppo": []}


def _train(tmp_path, *argv):
    run_dir = tmp_path / "run"
    train.main([*argv, "--run-dir", str(run_dir), "--no-progress", "--eval-episodes", "300",
                "--continuity-goals", "30"])
    return run_dir, json.loads((run_dir / "summary.json").read_text())


@pytest.mark.slow
@pytest.mark.parametrize("algo,msr", ROWS, ids=[f"{'msr-' if m else ''}{a}" for a, m in ROWS])
def test_every_row_reaches_90_percent_success_on_point(tmp_path, algo, msr):
    argv = ["--algo", algo, "--task", "point", *SHORT[algo]] + (["--msr"] if msr else [])
    run_dir, summary = _train(tmp_path, *argv)
    assert summary["success_rate"] >= 0.9, summary
    # The jitted chunk is traced (compiled) once for the whole run.
    assert summary["chunk_traces"] == 1
    rows = (run_dir / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) - 1 >= 3  # several chunks ran on that one compilation
    header = rows[0].split(",")
    for col in ("env_steps", "return_mean", "success_rate", "msr_kl"):
        assert col in header
    timing = (run_dir / "timing.csv").read_text().splitlines()
    assert "steps_per_second" in timing[0] and len(timing) == len(rows)
    # The paper's continuity metrics are reported for the trained policy.
    assert summary["num_achievable"] > 25
    assert 0.0 <= summary["adjacent_success_rate"] <= 1.0 and summary["kl_adjacent"] >= 0.0
    if msr:  # the regulariser was live: KL between clean and perturbed goals was measured
        last = dict(zip(header, rows[-1].split(",")))
        assert float(last["msr_kl"]) > 0.0
    for f in ("config.json", "params.msgpack", "heatmap.png", "curves.png"):
        assert (run_dir / f).exists()


@pytest.mark.slow
def test_her_beats_sac_on_sparse_point_at_equal_budget(tmp_path):
    _, her = _train(tmp_path / "her", "--algo", "her", "--task", "point_sparse", *SHORT["her"])
    _, sac = _train(tmp_path / "sac", "--algo", "sac", "--task", "point_sparse", *SHORT["sac"])
    assert her["steps"] == sac["steps"]
    assert her["success_rate"] >= 0.9 and her["success_rate"] > sac["success_rate"] + 0.3, (her, sac)


@pytest.mark.slow
def test_num_seeds_trains_vmapped_seeds_and_reports_spread(tmp_path):
    _, summary = _train(tmp_path, "--algo", "ppo", "--num-seeds", "2", "--total-steps", "65536")
    assert summary["num_seeds"] == 2 and len(summary["per_seed"]["success_rate"]) == 2
    assert summary["per_seed"]["success_rate"] != summary["per_seed"]["return_mean"]
    assert summary["success_rate_std"] >= 0.0 and "return_std" in summary
    assert summary["chunk_traces"] == 1
