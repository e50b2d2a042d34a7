"""python -m msr_jax.reproduce: the table writer on known numbers, argument checks, a
tiny end-to-end reproduction on `point` (resumable) and a tiny vmapped ablation."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import jax
import numpy as np
import pytest
from flax import serialization

from msr_jax import reproduce as rp
from msr_jax.experiment import Experiment, build
from msr_jax.runner.loop import run

ROOT = Path(__file__).resolve().parents[1]
NAN = float("nan")

# --------------------------------------------------------------------------- the table writer


def _known_rows():
    her = rp.RowResult(
        "her", "HER",
        per_seed={"kl_adjacent": [0.5, NAN], "return_gap": [-0.25, -0.75], "return_mean": [-1.0, -3.0],
                  "adjacent_success_rate": [0.75, 0.25], "success_rate": [1.0, 0.5]},
        steps=50_000, wall_time_s=12.34, run_dirs=["out/runs/her"],
    )
    failed = rp.RowResult("ppo-msr", "MSR-GC-PPO", {}, 0, 0.0, ["out/runs/ppo-msr"],
                          error="chunk 3: non-finite q_loss")
    return [her, failed]


META = {"title": "The paper's table on `reach`", "device": "cpu-2core", "preset": "paper", "num_seeds": 2,
        "total_wall_time_s": 12.34, "notes": ["note a"]}

EXPECTED_MD = """\
# The paper's table on `reach`

Device: cpu-2core · preset: paper · seeds: 2 · total wall time: 12.3 s

| row | D_KL | return gap | J | adjacent success % | success % | steps / seed | wall time (s) |
|---|---|---|---|---|---|---|---|
| HER | 0.5 ± 0 [1/2 seeds] | -0.5 ± 0.25 | -2.00 ± 1.00 (paper -1.16) \
| 50.00 ± 25.00 (paper 98.98) | 75.00 ± 25.00 (paper 94.60) | 50,000 | 12.3 |
| MSR-GC-PPO (failed: chunk 3: non-finite q_loss) | n/a | n/a | n/a (paper -1.03) \
| n/a (paper 98.79) | n/a (paper 98.05) | 0 | 0.0 |

note a
"""


def test_table_writer_gives_mean_std_over_seeds_and_the_papers_value_beside_ours(tmp_path):
    table = rp.build_table(_known_rows(), rp.columns_for((1.0,)), rp.PAPER["reach"], META)
    rp.write_table(tmp_path, table)
    assert (tmp_path / "table.md").read_text() == EXPECTED_MD

    saved = json.loads((tmp_path / "table.json").read_text())
    assert [c["key"] for c in saved["columns"]] == [
        "kl_adjacent", "return_gap", "return_mean", "adjacent_success_rate", "success_rate"]
    her, failed = saved["rows"]
    assert (her["row"], her["name"], her["num_seeds"], her["steps"], her["wall_time_s"], her["error"]) == (
        "her", "HER", 2, 50_000, 12.34, None)
    assert her["metrics"] == {
        "kl_adjacent": {"mean": 0.5, "std": 0.0, "per_seed": [0.5, None], "paper": None},
        "return_gap": {"mean": -0.5, "std": 0.25, "per_seed": [-0.25, -0.75], "paper": None},
        "return_mean": {"mean": -2.0, "std": 1.0, "per_seed": [-1.0, -3.0], "paper": -1.16},
        "adjacent_success_rate": {"mean": 50.0, "std": 25.0, "per_seed": [75.0, 25.0], "paper": 98.98},
        "success_rate": {"mean": 75.0, "std": 25.0, "per_seed": [100.0, 50.0], "paper": 94.60},
    }
    assert failed["error"] == "chunk 3: non-finite q_loss"
    assert failed["metrics"]["success_rate"] == {"mean": None, "std": None, "per_seed": [], "paper": 98.05}
    assert {k: saved[k] for k in META} == META


def test_without_paper_values_cells_are_ours_alone():
    table = rp.build_table(_known_rows()[:1], rp.columns_for((1.0,)), None, META)
    line = rp.render_markdown(table).splitlines()[6]
    assert line == ("| HER | 0.5 ± 0 [1/2 seeds] | -0.5 ± 0.25 | -2.00 ± 1.00 | 50.00 ± 25.00 | 75.00 ± 25.00 "
                    "| 50,000 | 12.3 |")
    assert "paper" not in table["rows"][0]["metrics"]["success_rate"]


def test_mean_std_is_over_finite_seeds_with_population_std():
    assert rp.mean_std([1.0, 2.0, 3.0, 4.0]) == (2.5, math.sqrt(1.25))
    assert rp.mean_std([NAN, 2.0, 4.0]) == (3.0, 1.0)
    assert rp.mean_std([NAN, NAN]) == (None, None) and rp.mean_std([]) == (None, None)


def test_several_grid_multipliers_give_one_adjacent_column_each():
    cols = rp.columns_for((0.01, 0.1, 1.0))
    assert [c.key for c in cols][:3] == ["kl_adjacent_x0.01", "kl_adjacent_x0.1", "kl_adjacent_x1"]
    assert cols[0].label == "D_KL (ε = 0.01δ)" and cols[-1].key == "success_rate"
    assert len(cols) == 3 * 3 + 2


def test_paper_values_follow_the_papers_row_order():
    reach, vvc = rp.PAPER["reach"], rp.PAPER["vvc"]
    assert reach["success_rate"] == {"sac": 0.20, "sac-msr": 99.95, "her": 94.60, "her-msr": 90.69,
                                     "ppo": 0.04, "ppo-msr": 98.05}
    assert reach["adjacent_success_rate"]["ppo"] == 44.63 and reach["return_mean"]["her-msr"] == -0.96
    assert rp.PAPER["push"]["return_mean"]["her-msr"] == -16.31 and vvc["success_rate"]["ppo-msr"] == 26.52
    assert "kl_adjacent" not in reach and "point" not in rp.PAPER


def test_a_sweeps_runs_are_regrouped_into_one_row_per_value(tmp_path):
    # One vmapped run of 2 values × 2 seeds: run r = v·2 + s.
    (tmp_path / "summary.json").write_text(json.dumps({
        "steps": 100, "wall_time_s": 7.0,
        "per_seed": {"success_rate": [0.1, 0.2, 0.3, None]},
        "final_chunk_per_seed": {"msr_active": [1.0, 1.0, 0.0, 0.0]},
    }))
    run = rp.RunPlan(SimpleNamespace(run=SimpleNamespace(run_dir=str(tmp_path))), None, {})
    plan = rp.Plan("t", runs=[run], rows=[rp.RowPlan("beta=0", "β = 0", [(0, [0, 1])]),
                                          rp.RowPlan("beta=10", "β = 10", [(0, [2, 3])])])
    low, high = (rp.row_result(r, plan, {}) for r in plan.rows)
    assert low.per_seed == {"success_rate": [0.1, 0.2], "train_msr_active": [1.0, 1.0]}
    assert high.per_seed["success_rate"][0] == 0.3 and math.isnan(high.per_seed["success_rate"][1])
    assert (low.steps, low.wall_time_s, high.per_seed["train_msr_active"]) == (100, 7.0, [0.0, 0.0])


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["--task", "moon"], "unknown task 'moon'"),
        (["--rows", "ppo,dqn"], "unknown row 'dqn'"),
        (["--rows", "ppo,ppo"], "named twice"),
        (["--preset", "slow"], "preset"),
        (["--seeds", "0"], "seeds: must be >= 1"),
        (["--total-steps", "-5"], "total_steps"),
        (["--num-envs", "0"], "num_envs: must be"),
        (["--ablate", "gamma", "--values", "1"], "unknown hyper-parameter 'gamma'"),
        (["--ablate", "beta"], "at least one value"),
        (["--ablate", "beta", "--values", "-1"], "values >= 0"),
        (["--ablate", "N", "--values", "1.5"], "whole numbers"),
        (["--ablate", "beta", "--values", "0.1", "--algo", "dqn"], "algo"),
        (["--ablate", "beta", "--values", "0.1", "--rows", "ppo"], "rows: not with --ablate"),
        (["--values", "0.1"], "only with --ablate"),
        (["--ablate", "beta", "--values", "0.1", "--per-delta"], "per_delta"),
        (["--backend", "mujoco"], "only the Panda tasks"),
        (["--task", "reach", "--backend", "bullet"], "backend must be one of"),
    ],
)
def test_bad_input_fails_in_one_line_before_anything_runs(tmp_path, capsys, argv, needle):
    out = tmp_path / "out"
    task = [] if "--task" in argv else ["--task", "point"]
    with pytest.raises(SystemExit) as exit_:
        rp.main([*task, *argv, "--out", str(out)])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and needle in err and err.count("\n") == 1, err
    assert not out.exists()


def _small(out, *extra):
    return ["--task", "point", "--preset", "fast", "--seeds", "2", "--total-steps", "8192",
            "--chunk-steps", "8192", "--eval-episodes", "50", "--continuity-goals", "100",
            "--out", str(out), "--no-progress", *extra]


def test_a_run_dir_holding_other_settings_is_refused_and_a_checkpoint_means_resume(tmp_path, capsys):
    out = tmp_path / "out"
    plan = rp.plan_rows(rp.Args(**{"task": "point", "preset": "fast", "rows": "ppo", "seeds": 2}), out)
    assert rp.run_status(plan.runs[0], force=False) == "new"
    (plan.runs[0].run_dir / "checkpoints" / "3").mkdir(parents=True)
    (plan.runs[0].run_dir / "config.json").write_text(json.dumps({"reproduce": {"row": "sac"}}))
    with pytest.raises(ValueError, match="other settings"):
        rp.run_status(plan.runs[0], force=False)
    assert rp.run_status(plan.runs[0], force=True) == "partial"
    with pytest.raises(SystemExit):
        rp.main(_small(out, "--rows", "ppo"))
    assert "other settings; pass --force" in capsys.readouterr().err


# --------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def compile_cache(tmp_path_factory):
    """A persistent XLA cache shared by this file's subprocesses: rows with the same actor
    (ppo, ppo-msr, the ablation) then compile their init and evaluation once."""
    return str(tmp_path_factory.mktemp("xla-cache"))


def _cli(cache, *argv):
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": cache, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}
    p = subprocess.run([sys.executable, "-m", "msr_jax.reproduce", *argv], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    return p


@pytest.mark.slow
def test_a_row_and_its_msr_twin_train_in_one_program_and_a_rerun_skips_it(tmp_path, compile_cache, capsys):
    out = tmp_path / "out"
    _cli(compile_cache, *_small(out, "--rows", "ppo,ppo-msr"))
    table = json.loads((out / "table.json").read_text())
    assert [r["row"] for r in table["rows"]] == ["ppo", "ppo-msr"]
    assert table["task"] == "point" and table["preset"] == "fast" and table["device"].startswith("cpu")
    for row in table["rows"]:
        assert row["num_seeds"] == 2 and row["steps"] == 8192 and row["wall_time_s"] > 0 and row["error"] is None
        for key, m in row["metrics"].items():
            assert len(m["per_seed"]) == 2 and m["paper"] is None  # the paper has no `point`
            if key.startswith("train_msr"):  # the twin program measures MSR's KL for both halves (λ = 0 in one)
                assert row["row"] == "ppo" or m["mean"] is not None
                continue
            assert m["mean"] is not None and math.isfinite(m["mean"]) and m["std"] >= 0, (row["row"], key, m)
        assert (out / "heatmaps" / f"{row['row']}.png").stat().st_size > 0
    twin = out / "runs" / "ppo+ppo-msr"
    summary = json.loads((twin / "summary.json").read_text())
    assert summary["num_seeds"] == 4 and summary["chunk_traces"] == 1  # both rows, one compiled program
    assert table["total_wall_time_s"] == pytest.approx(summary["wall_time_s"])  # the shared run counts once
    md = (out / "table.md").read_text()
    assert "| GC-PPO |" in md and "| MSR-GC-PPO |" in md and "(paper" not in md  # no paper values: none shown
    assert "MSR KL (training)" in md and "hinge active % (training)" in md

    # The twin's MSR-off half is the plain row: GC-PPO without MSR on the same seeds, bit for bit.
    # (Vmapped alike: the number of runs vmapped side by side changes XLA's rounding by itself.)
    plain = tmp_path / "plain"
    exp = (Experiment.from_preset("ppo", "point", "fast").with_algo(total_steps=8192, chunk_steps=8192)
           .with_run(run_dir=str(plain), num_seeds=4, eval_episodes=50, continuity_goals=0, progress=False))
    agent, env = build(exp)
    run(agent, env, exp.run, seed_index=(0, 1, 0, 1))
    ours = serialization.msgpack_restore((twin / "params.msgpack").read_bytes())
    ref = serialization.msgpack_restore((plain / "params.msgpack").read_bytes())
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(ref)):
        np.testing.assert_array_equal(np.asarray(a)[:2], np.asarray(b)[:2])

    mtime = (twin / "summary.json").stat().st_mtime_ns
    again = rp.main(_small(out, "--rows", "ppo,ppo-msr"))
    assert capsys.readouterr().out.count("finished earlier, skipped") == 1
    assert (twin / "summary.json").stat().st_mtime_ns == mtime
    assert [r["metrics"] for r in again["rows"]] == [r["metrics"] for r in table["rows"]]


@pytest.mark.slow
def test_an_ablation_of_beta_trains_every_value_in_one_vmapped_run(tmp_path, compile_cache):
    out = tmp_path / "abl"
    # β = 0: every sample's KL is above the margin; β = 10: none is. Same seed, one compilation.
    argv = _small(out, "--ablate", "beta", "--values", "0", "10", "--algo", "ppo")
    argv[argv.index("--seeds") + 1] = "1"
    _cli(compile_cache, *argv)
    table = json.loads((out / "table.json").read_text())
    assert table["kind"] == "ablation" and table["ablate"] == "beta" and table["values"] == [0.0, 10.0]
    assert [r["row"] for r in table["rows"]] == ["beta=0", "beta=10"]
    active = [r["metrics"]["train_msr_active"]["mean"] for r in table["rows"]]
    assert active[0] > 50.0 and active[1] == 0.0, active  # the values reached the loss
    assert all(math.isfinite(r["metrics"]["return_mean"]["mean"]) for r in table["rows"])
    summary = json.loads((out / "runs" / "beta" / "summary.json").read_text())
    assert summary["num_seeds"] == 2 and summary["chunk_traces"] == 1  # both values, one compiled run
    config = json.loads((out / "runs" / "beta" / "config.json").read_text())["reproduce"]
    assert config["seed_index"] == [0, 0] and config["msr_hp"]["beta"] == [0.0, 10.0]
    assert (out / "table.md").read_text().count("| β = ") == 2


def test_a_merged_table_keeps_the_earlier_rows_it_does_not_retrain_and_says_where_each_came_from():
    earlier = rp.build_table(_known_rows(), rp.columns_for((1.0,)), rp.PAPER["reach"],
                             {**META, "command": "python -m msr_jax.reproduce --task reach", "device": "gpu-a"})
    redo = rp.RowResult("her", "HER", {"success_rate": [0.5, 0.5]}, 10, 3.0, ["out/runs/her-new"])
    twin = rp.RowResult("her-msr", "MSR-HER", {"success_rate": [1.0, 1.0]}, 10, 3.0, ["out/runs/her-new"])
    table = rp.build_table([redo, twin], rp.columns_for((1.0,)), rp.PAPER["reach"],
                           {**META, "command": "python -m msr_jax.reproduce --rows her,her-msr", "device": "gpu-b"})
    merged = rp.merge_tables(earlier, table)
    assert [r["row"] for r in merged["rows"]] == ["her", "ppo-msr", "her-msr"]  # earlier order, then additions
    assert merged["rows"][0]["metrics"]["success_rate"]["mean"] == 50.0 and merged["rows"][0]["device"] == "gpu-b"
    assert merged["rows"][1]["device"] == "gpu-a" and merged["device"] == "gpu-a + gpu-b"
    assert merged["total_wall_time_s"] == pytest.approx(0.0 + 3.0)  # the failed row's 0 s, the shared run once
    assert merged["notes"][-1] == ("Merged: her, her-msr from `python -m msr_jax.reproduce --rows her,her-msr` on "
                                   "gpu-b; ppo-msr from `python -m msr_jax.reproduce --task reach` on gpu-a")
