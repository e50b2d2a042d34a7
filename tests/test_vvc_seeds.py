"""benchmarks/vvc_seeds.py at a tiny size: VVC's seeds pooled in one process against one process each."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import vvc_seeds  # noqa: E402


@pytest.mark.slow
def test_pooled_and_separate_seeds_train_and_their_rates_add_up(tmp_path):
    from msr_jax.eval.plots import read_csv_columns

    out, js = tmp_path / "vs", tmp_path / "vs.json"
    vvc_seeds.main(["--seeds", "2", "--layouts", "pooled", "separate", "--num-envs", "4", "--chunk-steps", "64",
                    "--chunks", "2", "--learning-starts", "64", "--workers", "2",
                    "--extra", "--algo.hidden 16 16 --algo.batch-size 32", "--out", str(out), "--json", str(js)])
    data = json.loads(js.read_text())
    pooled, separate = data["rows"]
    assert (pooled["layout"], pooled["processes"], pooled["seeds_per_process"]) == ("pooled", 1, 2)
    assert (separate["layout"], separate["processes"], separate["seeds_per_process"]) == ("separate", 2, 1)
    # the pooled process trained both seeds, each separate one its own
    seeds = {d.name: len(json.loads((d / "summary.json").read_text())["per_seed"]["success_rate"])
             for d in out.iterdir() if d.is_dir()}
    assert seeds == {"pooled-s0": 2, "separate-s0": 1, "separate-s1": 1}
    for row, dirs in ((pooled, ["pooled-s0"]), (separate, ["separate-s0", "separate-s1"])):
        # chunk 1 is each process's only learning chunk: its env steps/s, summed over the processes
        own = [float(read_csv_columns(out / d / "timing.csv")["steps_per_second"][1]) for d in dirs]
        assert row["chunk_env_steps_per_s"] == [[r] for r in own]
        assert row["env_steps_per_s"] == pytest.approx(sum(own))
    assert data["ratios"]["pooled/separate"] == pytest.approx(pooled["env_steps_per_s"] / separate["env_steps_per_s"])
    assert data["machine"]["platform"] and np.isfinite(data["ratios"]["separate/pooled"])
