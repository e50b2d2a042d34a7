"""benchmarks/vvc_seeds.py's layouts, commands and arithmetic (`gpu.sh vvc-seeds`'s dry run in
tests/test_gpu_sh.py trains its pooled layout end to end)."""

import sys
from argparse import Namespace
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import vvc_seeds  # noqa: E402


def test_each_layout_puts_its_seeds_in_its_processes():
    assert vvc_seeds.processes("alone", 3) == [(0, 1)]
    assert vvc_seeds.processes("pooled", 3) == [(0, 3)]
    assert vvc_seeds.processes("separate", 3) == [(0, 1), (1, 1), (2, 1)]
    args = Namespace(chunk_steps=64, chunks=3, num_envs=4, updates_per_step=16, learning_starts=64, extra="--x 1")
    line = " ".join(vvc_seeds.command(2, 1, args, Path("/r")))
    for part in ("--algo her --task vvc", "--seed 2", "--num-seeds 1", "--num-envs 4", "--algo.updates-per-step 16",
                 "--total-steps 192", "--algo.learning-starts 64", "--x 1", "--run-dir /r"):
        assert part in line


def test_the_rate_is_the_learning_chunks_and_ratios_divide_the_layouts(tmp_path):
    (tmp_path / "timing.csv").write_text("chunk,wall_time_s,chunk_s,eval_s,steps_per_second\n"
                                         "0,10,9,0,50\n1,20,10,0,100\n2,30,10,0,120\n3,40,10,0,110\n")
    # chunks of 100 env steps, learning from step 200: chunks 2 and 3
    assert vvc_seeds.learning_rates(tmp_path, 200, 100) == [120.0, 110.0]
    rows = [{"layout": "pooled", "env_steps_per_s": 60.0}, {"layout": "separate", "env_steps_per_s": 80.0}]
    assert vvc_seeds.ratios(rows) == {"pooled/separate": pytest.approx(0.75), "separate/pooled": pytest.approx(4 / 3)}
