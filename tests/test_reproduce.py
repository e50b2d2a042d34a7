"""python -m msr_jax.reproduce: the table writer on known numbers, argument checks, one
truth for MSR's settings (a sweep's and a twin's records), a tiny end-to-end reproduction
on `point` (a row beside its MSR twin; rerun and skipped) and a tiny vmapped ablation."""

import contextlib
import csv
import dataclasses
import fcntl
import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from flax import serialization

from msr_jax import plan as pl
from msr_jax import reproduce as rp
from msr_jax.config_json import from_json, to_json
from msr_jax.eval import table as tb
from msr_jax.experiment import Experiment, build
from msr_jax.msr import MSRConfig
from msr_jax.runner.config import Sweep
from msr_jax.runner.loop import run

ROOT = Path(__file__).resolve().parents[1]
NAN = float("nan")

# --------------------------------------------------------------------------- the table writer


def _known_rows():
    her = tb.RowResult(
        "her", "HER",
        per_seed={"kl_adjacent": [0.5, NAN], "return_gap": [-0.25, -0.75], "return_mean": [-1.0, -3.0],
                  "adjacent_success_rate": [0.75, 0.25], "success_rate": [1.0, 0.5]},
        steps=50_000, wall_time_s=12.34, run_dirs=["out/runs/her"],
    )
    failed = tb.RowResult("ppo-msr", "MSR-GC-PPO", {}, 0, 0.0, ["out/runs/ppo-msr"],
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
    table = tb.build_table(_known_rows(), tb.columns_for((1.0,)), tb.PAPER["reach"], META)
    tb.write_table(tmp_path, table)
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
    table = tb.build_table(_known_rows()[:1], tb.columns_for((1.0,)), None, META)
    line = tb.render_markdown(table).splitlines()[6]
    assert line == ("| HER | 0.5 ± 0 [1/2 seeds] | -0.5 ± 0.25 | -2.00 ± 1.00 | 50.00 ± 25.00 | 75.00 ± 25.00 "
                    "| 50,000 | 12.3 |")
    assert "paper" not in table["rows"][0]["metrics"]["success_rate"]


def test_mean_std_is_over_finite_seeds_with_population_std():
    assert tb.mean_std([1.0, 2.0, 3.0, 4.0]) == (2.5, math.sqrt(1.25))
    assert tb.mean_std([NAN, 2.0, 4.0]) == (3.0, 1.0)
    assert tb.mean_std([NAN, NAN]) == (None, None) and tb.mean_std([]) == (None, None)


def test_several_grid_multipliers_give_one_adjacent_column_each():
    cols = tb.columns_for((0.01, 0.1, 1.0))
    assert [c.key for c in cols][:3] == ["kl_adjacent_x0.01", "kl_adjacent_x0.1", "kl_adjacent_x1"]
    assert cols[0].label == "D_KL (ε = 0.01δ)" and cols[-1].key == "success_rate"
    assert len(cols) == 3 * 3 + 2


def test_paper_values_follow_the_papers_row_order():
    reach, vvc = tb.PAPER["reach"], tb.PAPER["vvc"]
    assert reach["success_rate"] == {"sac": 0.20, "sac-msr": 99.95, "her": 94.60, "her-msr": 90.69,
                                     "ppo": 0.04, "ppo-msr": 98.05}
    assert reach["adjacent_success_rate"]["ppo"] == 44.63 and reach["return_mean"]["her-msr"] == -0.96
    assert tb.PAPER["push"]["return_mean"]["her-msr"] == -16.31 and vvc["success_rate"]["ppo-msr"] == 26.52
    assert "kl_adjacent" not in reach and "point" not in tb.PAPER


def test_the_footnote_promises_the_papers_values_only_where_it_has_some():
    assert "the paper's mean (Tables 1, 7, 8, 9)" in tb.paper_note("reach")
    assert tb.paper_note("point") == "The paper reports no results on `point`: the cells hold ours alone."


def _sweep_exp(run_dir, betas, seeds):
    """PPO on `point` with one run per (β, seed), as an ablation lays them out."""
    exp = Experiment.from_preset("ppo", "point", "fast", msr=True).with_run(run_dir=str(run_dir))
    return exp.with_sweep(dataclasses.replace(exp.algo.msr, beta=b) for b in betas for _ in range(seeds))


def test_a_sweeps_runs_are_regrouped_into_one_row_per_value_with_its_own_msr(tmp_path):
    # One vmapped run of 2 values × 2 seeds: run r = v·2 + s.
    (tmp_path / "summary.json").write_text(json.dumps({
        "steps": 100, "wall_time_s": 7.0,
        "per_seed": {"success_rate": [0.1, 0.2, 0.3, None]},
        "final_chunk_per_seed": {"msr_active": [1.0, 1.0, 0.0, 0.0]},
    }))
    runs = [pl.RunPlan(_sweep_exp(tmp_path, (0.0, 10.0), 2), None, {})]
    plan = pl.Plan("t", "point", runs=runs, rows=[pl.RowPlan("beta=0", "β = 0", [(0, [0, 1])]),
                                                  pl.RowPlan("beta=10", "β = 10", [(0, [2, 3])])])
    low, high = (pl.row_result(r, plan, {}) for r in plan.rows)
    assert low.per_seed == {"success_rate": [0.1, 0.2], "train_msr_active": [1.0, 1.0]}
    assert high.per_seed["success_rate"][0] == 0.3 and math.isnan(high.per_seed["success_rate"][1])
    assert (low.steps, low.wall_time_s, high.per_seed["train_msr_active"]) == (100, 7.0, [0.0, 0.0])
    assert (low.msr["beta"], high.msr["beta"]) == (0.0, 10.0)  # each row the β it trained with


# --------------------------------------------------------------------------- one truth for MSR


def test_a_sweep_records_each_runs_msr_and_its_traced_values_come_from_those_records(tmp_path):
    exp = _sweep_exp(tmp_path, (0.0, 0.5, 10.0), 2)
    assert exp.run.num_seeds == 6 and exp.algo.msr.beta == 0.0  # algo.msr: the first run's, not a default
    saved = json.loads(json.dumps(to_json(exp)))
    assert [m["beta"] for m in saved["experiment"]["sweep"]] == [0.0, 0.0, 0.5, 0.5, 10.0, 10.0]
    back = from_json(saved)
    assert back == exp and [m.beta for m in back.msr_per_run] == [0.0, 0.0, 0.5, 0.5, 10.0, 10.0]
    spec = pl.make_env("point").spec
    hp = back.msr_hparams(spec)
    np.testing.assert_array_equal(hp["beta"], np.float32([0, 0, 0.5, 0.5, 10, 10]))
    np.testing.assert_array_equal(hp["strength"], np.full(6, np.float32(MSRConfig().strength)))
    assert hp["epsilon"].shape == (6, spec.goal_dim)
    # A run with MSR off in a program with MSR (a twin's plain half) trains with λ = 0.
    twin = exp.with_sweep([dataclasses.replace(exp.algo.msr, enabled=False), exp.algo.msr])
    np.testing.assert_array_equal(twin.msr_hparams(spec)["strength"], np.float32([0.0, MSRConfig().strength]))
    assert twin.algo.msr.enabled and Experiment.from_preset("ppo", "point").msr_hparams(spec) is None


@pytest.mark.parametrize("sweep,needle", [
    ([MSRConfig(enabled=True, num_perturbations=4), MSRConfig(enabled=True)], "differ only in"),
    ([MSRConfig(enabled=True)], "one MSR config per run (2)"),
])
def test_a_sweep_that_one_program_cannot_train_is_refused(sweep, needle):
    exp = Experiment.from_preset("ppo", "point", "fast", msr=True).with_run(num_seeds=2)
    with pytest.raises(ValueError, match=re.escape(needle)):
        dataclasses.replace(exp, sweep=tuple(sweep))


def test_a_twin_run_dir_recorded_before_the_sweep_is_still_reused(tmp_path):
    # What a twin's config.json held before each run's MSR was recorded: the MSR twin's config
    # in algo.msr and the traced values built by hand under "reproduce"'s msr_hp.
    cfg = dataclasses.replace(pl.PlanConfig(task="point", rows="ppo,ppo-msr"),
                              run=dataclasses.replace(pl.RUN, num_seeds=2))
    (twin,) = pl.make_plan(cfg, tmp_path).runs
    old_exp = dataclasses.replace(twin.exp, sweep=(), run=twin.exp.run)
    eps = np.float32(twin.env.spec.msr_epsilon).tolist()
    lam = float(np.float32(MSRConfig().strength))
    old_hp = {"epsilon": [eps] * 4, "beta": [float(np.float32(0.1))] * 4, "strength": [0.0, 0.0, lam, lam]}
    saved = to_json(old_exp, reproduce={**twin.spec, "msr_hp": old_hp})
    saved["experiment"].pop("sweep")
    twin.run_dir.mkdir(parents=True)
    (twin.run_dir / "config.json").write_text(json.dumps(saved))
    (twin.run_dir / "summary.json").write_text("{}")
    assert twin.status(force=False) == "done"
    saved["reproduce"]["msr_hp"]["beta"][3] = 0.5  # a run that trained with other values is not reused
    (twin.run_dir / "config.json").write_text(json.dumps(saved))
    with pytest.raises(ValueError, match="other settings"):
        twin.status(force=False)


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
        (["--run-dir", "somewhere"], "reproduce puts every run under --out/runs/"),
        # the run options' own checks, raised while tyro builds the config (once a box)
        (["--log", "bogus"], "--log: must be one of tensorboard, wandb, none"),
        (["--eval-episodes", "0"], "eval_episodes"),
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


def test_the_run_options_are_train_pys_and_seeds_is_num_seeds():
    _, cfg, out = rp.parse(["--task", "point", "--seeds", "3", "--eval-every", "2", "--log", "none", "--out", "o"])
    assert (cfg.run.num_seeds, cfg.run.eval_every, cfg.run.log, out) == (3, 2, "none", Path("o"))
    _, same, _ = rp.parse(["--task", "point", "--num-seeds", "3", "--eval-every", "2", "--log", "none", "--out", "o"])
    assert same == cfg and cfg.run.keep_checkpoints == 1  # reproduce's runs keep their last checkpoint only


def _small(out, *extra):
    # PPO on point rolls out 64 envs × 64 steps: 6,000 steps asked train two rollouts.
    return ["--task", "point", "--preset", "fast", "--seeds", "2", "--total-steps", "6000",
            "--chunk-steps", "8192", "--eval-episodes", "50", "--continuity-goals", "100",
            "--out", str(out), "--no-progress", *extra]


def test_a_run_dir_holding_other_settings_is_refused_and_a_checkpoint_means_resume(tmp_path, capsys):
    out = tmp_path / "out"
    cfg = dataclasses.replace(pl.PlanConfig(task="point", rows="ppo"), run=dataclasses.replace(pl.RUN, num_seeds=2))
    plan = pl.make_plan(cfg, out)
    assert plan.runs[0].status(force=False) == "new"
    (plan.runs[0].run_dir / "checkpoints" / "3").mkdir(parents=True)
    (plan.runs[0].run_dir / "config.json").write_text(json.dumps({"reproduce": {"row": "sac"}}))
    with pytest.raises(ValueError, match="other settings"):
        plan.runs[0].status(force=False)
    assert plan.runs[0].status(force=True) == "partial"
    with pytest.raises(SystemExit):
        rp.main(_small(out, "--rows", "ppo"))
    assert "other settings; pass --force" in capsys.readouterr().err


# --------------------------------------------------------------------------- end to end


def _cli(*argv):
    env = {**os.environ, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}
    p = subprocess.run([sys.executable, "-m", "msr_jax.reproduce", *argv], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    return p


@contextlib.contextmanager
def _locked(path: Path):
    with open(path, "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _once(tmp_path_factory, name: str, argv_for) -> tuple[Path, str]:
    """(out dir, stdout) of `python -m msr_jax.reproduce *argv_for(out)`, run once per session:
    in a dir the session's xdist workers share, so it trains once wherever its tests run."""
    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    out, log = shared / name, shared / f"{name}.stdout"
    with _locked(shared / f"{name}.lock"):
        if not log.exists():
            log.write_text(_cli(*argv_for(out)).stdout)
    return out, log.read_text()


@pytest.fixture(scope="module")
def twin(tmp_path_factory):
    """GC-PPO beside MSR-GC-PPO on `point`, 2 seeds each, in one program (6,000 steps asked)."""
    return _once(tmp_path_factory, "reproduce-twin", lambda out: _small(out, "--rows", "ppo,ppo-msr"))


def _csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _floats(values) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], np.float64)


@pytest.mark.slow
def test_a_row_and_its_msr_twin_train_in_one_program(twin):
    out, _ = twin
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
    summary = json.loads((out / "runs" / "ppo+ppo-msr" / "summary.json").read_text())
    assert summary["num_seeds"] == 4 and summary["chunk_traces"] == 1  # both rows, one compiled program
    assert table["total_wall_time_s"] == pytest.approx(summary["wall_time_s"])  # the shared run counts once
    md = (out / "table.md").read_text()
    assert "| GC-PPO |" in md and "| MSR-GC-PPO |" in md and "(paper" not in md  # no paper values: none shown
    assert "MSR KL (training)" in md and "hinge active % (training)" in md


@pytest.mark.slow
def test_a_twins_plain_row_records_msr_off_and_its_msr_row_msr_on(twin):
    out, _ = twin
    saved = json.loads((out / "runs" / "ppo+ppo-msr" / "config.json").read_text())
    sweep = saved["experiment"]["sweep"]  # seeds 0, 1 of GC-PPO, then seeds 0, 1 of MSR-GC-PPO
    assert [m["enabled"] for m in sweep] == [False, False, True, True]
    assert sweep[2] == saved["experiment"]["algo"]["msr"] and sweep[2]["strength"] == MSRConfig().strength
    assert saved["reproduce"]["seed_index"] == [0, 1, 0, 1] and "msr_hp" not in saved["reproduce"]
    rows = {r["row"]: r for r in json.loads((out / "table.json").read_text())["rows"]}
    assert rows["ppo"]["msr"]["enabled"] is False and rows["ppo-msr"]["msr"]["enabled"] is True


@pytest.mark.slow
def test_each_twin_row_has_its_own_metrics_curves_and_tensorboard_run(twin):
    out, _ = twin
    run_dir = out / "runs" / "ppo+ppo-msr"
    last = json.loads((run_dir / "summary.json").read_text())["final_chunk_per_seed"]
    for row, seeds in (("ppo", slice(0, 2)), ("ppo-msr", slice(2, 4))):
        rows = _csv(run_dir / row / "metrics.csv")
        assert [int(r["chunk"]) for r in rows] == [0, 1]
        for col in ("return_mean", "msr_kl"):  # the last chunk's mean over this row's seeds alone
            assert float(rows[-1][col]) == pytest.approx(np.nanmean(_floats(last[col])[seeds]), rel=1e-9), col
        assert (run_dir / row / "curves.png").stat().st_size > 0 and (out / "curves" / f"{row}.png").exists()
        assert list((run_dir / row).glob("events.out.tfevents.*"))  # a TensorBoard run of its own
    assert not (run_dir / "metrics.csv").exists() and not (run_dir / "curves.png").exists()
    assert not list(run_dir.glob("events.out.tfevents.*"))  # nothing averaged over both rows


@pytest.mark.slow
def test_the_console_shows_one_header_per_program_and_the_seeds_asked(twin):
    _, stdout = twin
    lines = stdout.splitlines()
    headers = [i for i, line in enumerate(lines) if line.startswith("─")]
    assert len(headers) == 1 and "[1/1] GC-PPO + MSR-GC-PPO, in one program" in lines[headers[0]], stdout
    assert lines[headers[0] + 1].startswith("compiling")  # under a header: its run
    assert "\nppo (2 seeds): success" in stdout and "\nppo-msr (2 seeds): success" in stdout
    assert "8,192 steps per seed × 2 seed(s) for each of ppo, ppo-msr in" in stdout and "× 4 seed" not in stdout


@pytest.mark.slow
def test_the_notes_say_where_steps_were_rounded_up_and_promise_no_paper_values_for_point(twin):
    out, _ = twin
    notes = json.loads((out / "table.json").read_text())["notes"]
    ppo = Experiment.from_preset("ppo", "point", "fast").algo
    rollout = ppo.num_envs * ppo.n_steps  # PPO trains whole rollouts
    trained = math.ceil(6000 / rollout) * rollout
    assert trained > 6000 and (f"Steps rounded up to whole chunks: GC-PPO and MSR-GC-PPO trained {trained:,} env "
                               f"steps per seed (asked 6,000: 2 chunks of {rollout:,}, a whole number of rollouts "
                               f"of {ppo.num_envs} envs).") in notes
    assert not any("paper's mean" in n for n in notes)
    assert any("The paper reports no results on `point`" in n for n in notes)
    md = (out / "table.md").read_text()
    assert all(n in md.splitlines() for n in notes)


@pytest.mark.slow
def test_the_twins_msr_off_half_is_the_plain_row(twin, tmp_path):
    # GC-PPO without MSR on the same seeds, bit for bit. (Vmapped alike: the number of runs
    # vmapped side by side changes XLA's rounding by itself.)
    out, _ = twin
    plain = tmp_path / "plain"
    exp = (Experiment.from_preset("ppo", "point", "fast").with_algo(total_steps=6000, chunk_steps=8192)
           .with_run(run_dir=str(plain), num_seeds=4, eval_episodes=50, continuity_goals=0, progress=False))
    agent, env = build(exp)
    run(agent, env, exp.run, sweep=Sweep(seed_index=(0, 1, 0, 1)))
    ours = serialization.msgpack_restore((out / "runs" / "ppo+ppo-msr" / "params.msgpack").read_bytes())
    ref = serialization.msgpack_restore((plain / "params.msgpack").read_bytes())
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(ref)):
        np.testing.assert_array_equal(np.asarray(a)[:2], np.asarray(b)[:2])


@pytest.mark.slow
def test_a_rerun_skips_the_finished_program_and_prints_the_whole_table_into_a_pipe(twin, tmp_path, capsys):
    out = tmp_path / "out"
    shutil.copytree(twin[0], out)
    summary = out / "runs" / "ppo+ppo-msr" / "summary.json"
    table, mtime = json.loads((out / "table.json").read_text()), summary.stat().st_mtime_ns
    again = rp.main(_small(out, "--rows", "ppo,ppo-msr"))
    printed = capsys.readouterr().out
    assert printed.count("finished earlier, skipped") == 1 and summary.stat().st_mtime_ns == mtime
    assert [r["metrics"] for r in again["rows"]] == [r["metrics"] for r in table["rows"]]
    # pytest's capture is no terminal, as a pipe: the table comes whole, as table.md has it
    shown = printed.splitlines()
    assert all(line in shown for line in (out / "table.md").read_text().splitlines() if line.startswith("| "))
    assert "…" not in printed


@pytest.mark.slow
def test_an_ablation_of_beta_trains_every_value_in_one_vmapped_run_and_records_each(tmp_path):
    out = tmp_path / "abl"
    # β = 0: every sample's KL is above the margin; β = 10: none is. Same seed, one compilation.
    argv = _small(out, "--ablate", "beta", "--values", "0", "10", "--algo", "ppo")
    argv[argv.index("--seeds") + 1] = "1"
    _cli(*argv)
    table = json.loads((out / "table.json").read_text())
    assert table["kind"] == "ablation" and table["ablate"] == "beta" and table["values"] == [0.0, 10.0]
    assert [r["row"] for r in table["rows"]] == ["beta=0", "beta=10"]
    active = [r["metrics"]["train_msr_active"]["mean"] for r in table["rows"]]
    assert active[0] > 50.0 and active[1] == 0.0, active  # the values reached the loss
    assert all(math.isfinite(r["metrics"]["return_mean"]["mean"]) for r in table["rows"])
    run_dir = out / "runs" / "beta"
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["num_seeds"] == 2 and summary["chunk_traces"] == 1  # both values, one compiled run
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["reproduce"]["seed_index"] == [0, 0]
    # The record says which β each run trained with: the values asked for, in their order.
    assert [m["beta"] for m in saved["experiment"]["sweep"]] == [0.0, 10.0]
    assert [r["msr"]["beta"] for r in table["rows"]] == [0.0, 10.0]
    # Each value has its own metrics.csv: the hinge acts in every chunk at β = 0, in none at β = 10.
    hinge = {g: [float(r["msr_active"]) for r in _csv(run_dir / g / "metrics.csv")] for g in ("beta=0", "beta=10")}
    assert min(hinge["beta=0"]) > 0.5 and max(hinge["beta=10"]) == 0.0, hinge
    assert (out / "table.md").read_text().count("| β = ") == 2


def test_a_merged_table_keeps_the_earlier_rows_it_does_not_retrain_and_says_where_each_came_from():
    earlier = tb.build_table(_known_rows(), tb.columns_for((1.0,)), tb.PAPER["reach"],
                             {**META, "command": "python -m msr_jax.reproduce --task reach", "device": "gpu-a"})
    redo = tb.RowResult("her", "HER", {"success_rate": [0.5, 0.5]}, 10, 3.0, ["out/runs/her-new"])
    twin = tb.RowResult("her-msr", "MSR-HER", {"success_rate": [1.0, 1.0]}, 10, 3.0, ["out/runs/her-new"])
    table = tb.build_table([redo, twin], tb.columns_for((1.0,)), tb.PAPER["reach"],
                           {**META, "command": "python -m msr_jax.reproduce --rows her,her-msr", "device": "gpu-b"})
    merged = tb.merge_tables(earlier, table)
    assert [r["row"] for r in merged["rows"]] == ["her", "ppo-msr", "her-msr"]  # earlier order, then additions
    assert merged["rows"][0]["metrics"]["success_rate"]["mean"] == 50.0 and merged["rows"][0]["device"] == "gpu-b"
    assert merged["rows"][1]["device"] == "gpu-a" and merged["device"] == "gpu-a + gpu-b"
    assert merged["total_wall_time_s"] == pytest.approx(0.0 + 3.0)  # the failed row's 0 s, the shared run once
    assert merged["notes"][-1] == ("Merged: her, her-msr from `python -m msr_jax.reproduce --rows her,her-msr` on "
                                   "gpu-b; ppo-msr from `python -m msr_jax.reproduce --task reach` on gpu-a")


@pytest.mark.slow
def test_a_twin_cut_in_its_evaluation_finishes_on_the_same_command_and_train_py_resumes_it_per_row(tmp_path):
    """Ctrl-C in a twin's final evaluation: one true instruction (the same command; no table.md to
    point at), and that command then writes the table with the rows' training columns; train.py
    --resume of the twin's dir reports each row apart and keeps the dir reproduce's."""
    out = tmp_path / "out"
    argv = [sys.executable, "-m", "msr_jax.reproduce", "--task", "point", "--rows", "her,her-msr", "--seeds", "1",
            "--total-steps", "8000", "--chunk-steps", "4000", "--eval-episodes", "10", "--continuity-goals", "0",
            "--log", "none", "--no-progress", "--checkpoint-every", "1", "--out", str(out)]
    env = {**os.environ, "MSR_JAX_SIGNAL_AT": "evaluating:SIGINT"}
    cut = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    said = cut.stdout + cut.stderr
    assert cut.returncode == 130, said[-2000:]
    assert "the trained state is saved: the same reproduce command evaluates it" in said
    assert "python train.py --resume" not in said and "table.md" not in said, said[-2000:]
    again = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and "Traceback" not in again.stderr, again.stderr[-3000:]
    rows = {r["row"]: r for r in json.loads((out / "table.json").read_text())["rows"]}
    assert rows["her-msr"]["metrics"]["train_msr_kl"]["mean"] > 0  # the cut run's last chunk, kept for it
    twin = out / "runs" / "her+her-msr"
    resumed = subprocess.run([sys.executable, "train.py", "--resume", str(twin), "--no-progress"], cwd=ROOT,
                             capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    lines = resumed.stdout.splitlines()
    assert any(line.startswith("her (1 seed): success") for line in lines), resumed.stdout[-2000:]
    assert any(line.startswith("her-msr (1 seed): success") and "MSR KL" in line for line in lines)
    assert "reproduce" in json.loads((twin / "config.json").read_text())  # still reproduce's run: reused
    rerun = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0 and "finished earlier, skipped" in rerun.stdout, rerun.stdout[-2000:]
