"""The fast preset fits the machine: its shape follows JAX's backend (or --shape), the paper
preset is the paper's everywhere, and config.json records the shape; the compile cache."""

import dataclasses
import json
import os
import subprocess
import sys

import jax
import pytest

import train
from msr_jax import presets
from msr_jax.config_json import to_json
from msr_jax.experiment import Experiment
from msr_jax.msr import MSRConfig, subsample_rows
from msr_jax.runner import compile_cache
from msr_jax.runner.devices import shape_for


@pytest.mark.parametrize("algo", ["sac", "her", "ppo"])
@pytest.mark.parametrize("task", ["reach", "push"])
def test_the_fast_preset_takes_its_shape_from_the_backend(algo, task):
    cpu = Experiment.from_preset(algo, task, "fast", platform="cpu")
    gpu = Experiment.from_preset(algo, task, "fast", platform="gpu")
    assert (cpu.shape, gpu.shape) == ("cpu", "accelerator")
    if algo == "ppo":
        assert (cpu.algo.num_envs, gpu.algo.num_envs) == (1024, 4096)
        assert gpu.algo.num_envs * gpu.algo.n_steps % gpu.algo.minibatch_size == 0
    else:
        assert (cpu.algo.num_envs, cpu.algo.updates_per_step, cpu.algo.batch_size) == (16, 2, 256)
        assert (gpu.algo.num_envs, gpu.algo.updates_per_step, gpu.algo.batch_size) == (512, 8, 2048)
    assert gpu.algo.total_steps == presets.ACCELERATOR_STEPS[algo, task]
    # Everything but the shape is the same algorithm; SAC/HER's MSR runs on an eighth of the rows in both.
    for field in ("gamma", "lr", "hidden"):
        assert getattr(cpu.algo, field) == getattr(gpu.algo, field)
    assert cpu.algo.msr == gpu.algo.msr
    assert gpu.algo.msr.batch_fraction == (1.0 if algo == "ppo" else 0.125)


def test_the_fast_preset_runs_msr_on_an_eighth_of_the_batch_unless_told():
    """SAC/HER's fast preset: N = 16 on 32 of the 256 rows on a CPU, 256 of 2048 on an accelerator
    (the paper's batch); an explicit batch fraction (the command line's, or a library caller's) is
    kept, 1 included."""
    exp, _ = train.parse(["--algo", "her", "--task", "reach", "--msr", "--shape", "cpu"])
    msr = exp.algo.msr
    assert (msr.enabled, msr.num_perturbations, msr.batch_fraction) == (True, 16, 0.125)
    assert subsample_rows(exp.algo.batch_size, msr.batch_fraction) == 32
    exp, _ = train.parse(["--algo", "her", "--task", "reach", "--msr", "--shape", "cpu", "--algo.msr.batch-fraction",
                          "1"])
    assert exp.algo.msr.batch_fraction == 1.0
    given = Experiment.from_preset("sac", "push", msr=MSRConfig(enabled=True, batch_fraction=1.0), shape="cpu")
    assert given.algo.msr.batch_fraction == 1.0
    exp, _ = train.parse(["--algo", "her", "--task", "push", "--msr", "--shape", "accelerator"])
    assert subsample_rows(exp.algo.batch_size, exp.algo.msr.batch_fraction) == 256
    # The paper preset and the other tasks take the whole batch.
    for algo, task, preset, shape in (("her", "reach", "paper", "cpu"), ("her", "reach", "paper", "accelerator"),
                                      ("her", "point", "fast", "cpu"), ("sac", "vvc", "fast", "cpu")):
        assert Experiment.from_preset(algo, task, preset, msr=True, shape=shape).algo.msr.batch_fraction == 1.0


@pytest.mark.parametrize("algo", ["sac", "her", "ppo"])
def test_the_paper_preset_and_the_small_tasks_have_one_shape(algo):
    for task, preset in (("reach", "paper"), ("vvc", "paper"), ("point", "fast"), ("vvc", "fast")):
        cpu = Experiment.from_preset(algo, task, preset, platform="cpu")
        gpu = Experiment.from_preset(algo, task, preset, platform="tpu")
        if (task, preset) == ("vvc", "fast") and algo != "ppo":  # the authors' update ratio on an accelerator
            assert (cpu.algo.updates_per_step, gpu.algo.updates_per_step) == (4, 16) == (4, gpu.algo.num_envs)
            gpu = dataclasses.replace(gpu, algo=dataclasses.replace(gpu.algo, updates_per_step=4))
        assert cpu.algo == gpu.algo, (task, preset)
    paper = Experiment.from_preset(algo, "reach", "paper", platform="gpu").algo
    assert paper.num_envs == (16 if algo == "ppo" else 1)  # Tables 4 and 5


def test_shape_is_chosen_on_the_command_line_and_recorded():
    exp, _ = train.parse(["--algo", "ppo", "--task", "reach", "--shape", "accelerator"])
    assert exp.shape == "accelerator" and exp.algo.num_envs == 4096
    exp, _ = train.parse(["--algo", "ppo", "--task", "reach"])  # this machine
    assert exp.shape == ("cpu" if jax.default_backend() == "cpu" else "accelerator")
    saved = json.loads(json.dumps(to_json(exp)))
    assert saved["experiment"]["shape"] == exp.shape and saved["experiment"]["algo"]["num_envs"] == exp.algo.num_envs
    with pytest.raises(ValueError, match="shape"):
        shape_for("big")


def test_the_compile_cache_goes_to_a_user_dir_unless_jax_is_told_otherwise(tmp_path, monkeypatch):
    before = jax.config.jax_compilation_cache_dir
    try:
        monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
        assert compile_cache.enable() == str(tmp_path / "msr-jax" / "xla")
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "msr-jax" / "xla")
        monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "mine"))
        assert compile_cache.enable() == str(tmp_path / "mine")
        assert compile_cache.enable(False) is None and not jax.config.jax_enable_compilation_cache
    finally:
        jax.config.update("jax_enable_compilation_cache", True)
        jax.config.update("jax_compilation_cache_dir", before)
    exp, _ = train.parse(["--no-compile-cache"])
    assert exp.run.compile_cache is False


def test_the_compile_cache_keeps_programs_that_compile_in_milliseconds(tmp_path):
    """A run's dozens of small helpers are loaded on the next run, not recompiled (JAX alone
    keeps only programs of a second or more)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")} | {"XDG_CACHE_HOME": str(tmp_path)}
    code = ("from msr_jax.runner import compile_cache; compile_cache.enable(); import jax; "
            "print(float(jax.jit(lambda x: x * 3 + 1)(2.0)))")
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and p.stdout.split() == ["7.0"], p.stderr[-2000:]
    assert [f for f in (tmp_path / "msr-jax" / "xla").iterdir() if f.name.startswith("jit_")], "nothing cached"


def test_a_run_shorter_than_a_chunk_is_one_chunk_of_its_own_length():
    from msr_jax.agents.common import chunk_layout

    # The paper preset's SAC chunk is 10,000 steps: 64 asked are 64 trained, in one chunk.
    sac = Experiment.from_preset("sac", "point", "paper").with_algo(total_steps=64).algo
    assert sac.num_envs == 1 and sac.chunk_steps == 64 and chunk_layout(64, 1, sac.chunk_steps) == (64, 1)
    # A resume asking for more keeps the run's chunk, so its checkpoints keep their step counts.
    assert dataclasses.replace(sac, total_steps=640).chunk_steps == 64
    # PPO trains whole rollouts: 40 steps of 4 envs x 8 are two rollouts of 32.
    ppo = Experiment.from_preset("ppo", "point", "fast").with_algo(num_envs=4, n_steps=8, minibatch_size=32,
                                                                   total_steps=40, chunk_steps=4096).algo
    assert ppo.chunk_steps == 40 and chunk_layout(40, 32, ppo.chunk_steps) == (1, 2)


def test_ppo_on_other_num_envs_keeps_its_minibatches_per_rollout():
    from msr_jax.agents.ppo import PPOConfig

    cfg = PPOConfig(num_envs=64, n_steps=64, minibatch_size=1024)  # 4 minibatches of a 4096-step rollout
    assert cfg.with_num_envs(32).minibatch_size == 1024  # still divides: left alone
    assert cfg.with_num_envs(24).minibatch_size == 384  # 1536 / 4
    assert PPOConfig(num_envs=8, n_steps=2, minibatch_size=4).with_num_envs(3).minibatch_size == 6  # 6 / 4 isn't whole
    # train.py's --num-envs goes through it (the fast point preset is that first config).
    algo = train.parse(["--algo", "ppo", "--task", "point", "--shape", "cpu", "--num-envs", "24"])[0].algo
    assert (algo.num_envs, algo.n_steps, algo.minibatch_size) == (24, 64, 384)
