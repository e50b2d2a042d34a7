"""benchmarks/vvc_ab.py: variants run as train.py commands, each run's result and learning curve
read from its own files, and a second call that finds the runs done retrains nothing."""

import csv
import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import vvc_ab  # noqa: E402

TINY = ("--num-envs 2 --total-steps 128 --algo.chunk-steps 64 --algo.hidden 8 8 --algo.learning-starts 32 "
        "--algo.batch-size 16 --eval-episodes 2 --continuity-goals 0 --eval-every 1")


def test_command_puts_the_variant_on_train_py():
    line = " ".join(vvc_ab.command("flycraft_utd1", 3, 1000, "--eval-every 2"))
    assert line.startswith("train.py --algo her --task vvc ")
    for part in ("--vvc.timeout terminate", "--vvc.relabel sb3", "--vvc.goal-input flycraft",
                 "--algo.updates-per-step 16", "--seed 3", "--total-steps 1000", "--eval-every 2"):
        assert part in line
    # A variant naming its own algorithm replaces the base's.
    sac = " ".join(vvc_ab.command("sac", 0, None, ""))
    assert "--algo sac" in sac and "--algo her" not in sac and "--task vvc" in sac and "--total-steps" not in sac
    # Another base: GC-PPO on Push with 8x its minibatches.
    ppo = " ".join(vvc_ab.command("ppo_mb1024", 1, 4096, "", base="--algo ppo --task push"))
    assert ppo == "train.py --algo ppo --task push --algo.minibatch-size 1024 --seed 1 --total-steps 4096 --no-progress"


def _row(success, ret, steps):
    def st(values):
        return {"mean": float(np.mean(values)), "std": float(np.std(values)), "n": len(values)}
    return {"success_rate": st(success), "return_mean": st(ret), "steps": st(steps)}


def test_a_cell_is_percent_success_and_j_with_the_steps_only_where_a_run_stopped_short():
    assert vvc_ab.cell(_row([0.245], [-153.7], [200_000]), 200_000) == "24.5 % (J −154, 1 seed)"
    # Two seeds: 0.4 and 0.6 are 50 ± 10 %; J -100 and -120 are -110.
    assert vvc_ab.cell(_row([0.4, 0.6], [-100, -120], [504_000, 504_000]), 500_000) == "50.0 ± 10.0 % (J −110, 2 seeds)"
    assert vvc_ab.cell(_row([0.4, 0.6], [-100, -120], [300_000, 400_000]), 500_000) == \
        "50.0 ± 10.0 % (J −110, 2 seeds) at 350,000 ± 50,000 steps"
    assert vvc_ab.cell(_row([0.1], [-200], [96_000]), 200_000) == "10.0 % (J −200, 1 seed) at 96,000 steps"


def test_every_committed_ab_row_is_quoted_in_the_vvc_docs():
    # docs/tasks.md's A/B table has a row per variant ("| `name` | ...") and a column per result file.
    docs = (ROOT / "docs" / "tasks.md").read_text()
    rows = {line.split("`")[1]: line for line in docs.splitlines() if line.startswith("| `")}
    files = sorted((ROOT / "benchmarks" / "results").glob("vvc_ab-*.json"))
    assert files
    for path in files:
        assert f"`{path.name}`" in docs
        data = json.loads(path.read_text())
        for name, row in data["table"].items():
            assert vvc_ab.cell(row, data["total_steps"]) in rows.get(name, ""), (path.name, name)


def test_merging_runs_of_other_steps_is_refused(tmp_path):
    earlier = tmp_path / "earlier.json"
    earlier.write_text(json.dumps({"total_steps": 200_000, "runs": []}))
    with pytest.raises(SystemExit, match="trained 200000 steps per run, this call 500000"):
        vvc_ab.main(["--total-steps", "500000", "--out", str(tmp_path / "ab"), "--json", str(tmp_path / "ab.json"),
                     "--merge", str(earlier)])


def _run(variant, success, source):
    result = {"success_rate": success, "return_mean": -100.0, "episode_length": 200.0, "steps": 100}
    return {"variant": variant, "seed": 0, "result": result, "source": source}


def test_merged_files_give_each_run_once_sourced_to_the_call_that_trained_it(tmp_path):
    first, second = tmp_path / "first.json", tmp_path / "second.json"
    first.write_text(json.dumps({"total_steps": 100, "time": "T1", "runs": [_run("ours", 0.5, "this call")],
                                 "curves": {"ours-s0": [[100.0, 0.4, 0.5]]}}))
    # The second file merged the first (its run sourced there) and trained one run itself.
    second.write_text(json.dumps({"total_steps": 100, "time": "T2",
                                  "runs": [_run("ours", 0.5, "first.json of T1"), _run("timeout", 0.2, "this call")],
                                  "curves": {"ours-s0": [[100.0, 0.4, 0.5]], "timeout-s0": [[100.0, 0.1, 0.2]]}}))
    js = tmp_path / "ab.json"
    vvc_ab.main(["--variants", "ours", "timeout", "--seeds", "1", "--total-steps", "100", "--out", str(tmp_path / "ab"),
                 "--json", str(js), "--merge", str(first), str(second)])
    data = json.loads(js.read_text())
    assert [(r["variant"], r["source"]) for r in data["runs"]] == [("ours", "first.json of T1"),
                                                                  ("timeout", "second.json of T2")]
    assert data["table"]["ours"]["success_rate"] == {"mean": 0.5, "std": 0.0, "n": 1}
    assert data["table"]["timeout"]["success_rate"] == {"mean": 0.2, "std": 0.0, "n": 1}
    assert set(data["curves"]) == {"ours-s0", "timeout-s0"}


@pytest.mark.slow
def test_runs_are_read_from_their_dirs_and_a_second_call_reuses_them(tmp_path):
    out, js = tmp_path / "ab", tmp_path / "ab.json"
    argv = ["--variants", "ours", "timeout", "--seeds", "1", "--jobs", "2", "--workers", "1",
            "--extra", TINY, "--out", str(out), "--json", str(js)]
    vvc_ab.main(argv)
    data = json.loads(js.read_text())
    assert sorted((r["variant"], r["seed"]) for r in data["runs"]) == [("ours", 0), ("timeout", 0)]
    for run in data["runs"]:
        name = f"{run['variant']}-s0"
        summary = json.loads((out / name / "summary.json").read_text())
        assert run["status"] == "ok" and run["result"]["steps"] == 128
        assert (run["result"]["success_rate"], run["result"]["return_mean"]) == (summary["success_rate"],
                                                                                 summary["return_mean"])
        assert data["table"][run["variant"]]["success_rate"] == {"mean": summary["success_rate"], "std": 0.0, "n": 1}
        # The curve is the run's metrics.csv: one row per chunk of 64 env steps, each evaluated.
        rows = list(csv.DictReader((out / name / "metrics.csv").open()))
        as_json = [[float(r["env_steps"]), float(r["success_rate"]), float(r["eval_success_rate"])] for r in rows]
        assert data["curves"][name] == [[None if x != x else x for x in row] for row in as_json]
        assert [c[0] for c in data["curves"][name]] == [64.0, 128.0]
    config = json.loads((out / "timeout-s0" / "config.json").read_text())
    assert config["experiment"]["vvc"]["timeout"] == "terminate"
    assert json.loads((out / "ours-s0" / "config.json").read_text())["experiment"]["vvc"]["timeout"] != "terminate"
    # Called again, the runs are found on disk and nothing is trained.
    stamp = {p: p.stat().st_mtime for p in out.glob("*/summary.json")}
    vvc_ab.main(argv)
    again = json.loads(js.read_text())
    assert {p: p.stat().st_mtime for p in out.glob("*/summary.json")} == stamp
    assert all(r["source"] == "run dir found" for r in again["runs"])
    assert again["table"] == data["table"] and again["curves"] == data["curves"]


@pytest.mark.slow
def test_a_run_that_stopped_short_resumes_on_the_next_call_and_one_that_finished_is_read(tmp_path):
    """A table longer than one call: a run its time budget stopped trains on from its checkpoint when
    the step is called again, until it has all its steps; a finished one is only read."""
    out, js = tmp_path / "ab", tmp_path / "ab.json"
    argv = ["--variants", "ours", "--seeds", "1", "--jobs", "1", "--workers", "1",
            "--extra", TINY + " --checkpoint-every 1 --time-budget 0.0001", "--out", str(out), "--json", str(js)]
    vvc_ab.main(argv)  # the budget stops it after its first chunk of 64 steps
    first = json.loads(js.read_text())["runs"][0]
    assert first["result"]["steps"] == 64 and vvc_ab.run_state(out / "ours-s0") == "short"
    vvc_ab.main(argv)  # resumed: its second chunk, and it is done
    again = json.loads(js.read_text())["runs"][0]
    assert again["resumed"] and again["result"]["steps"] == 128 and vvc_ab.run_state(out / "ours-s0") == "done"
    assert "--resume" in " ".join(vvc_ab.resume_command(out / "ours-s0", TINY + " --time-budget 6"))
    assert vvc_ab.resume_command(out / "ours-s0", "--time-budget 6 --eval-every 1")[3:5] == ["--time-budget", "6"]
    vvc_ab.main(argv)
    assert json.loads(js.read_text())["runs"][0]["source"] == "run dir found"
