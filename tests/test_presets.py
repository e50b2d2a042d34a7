"""The fast preset fits the machine: its shape follows JAX's backend (or --shape), the paper
preset is the paper's everywhere, and config.json records the shape; the compile cache."""

import json

import jax
import pytest

import train
from msr_jax import compile_cache, presets
from msr_jax.experiment import Experiment, to_json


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
    # Everything but the shape is the same algorithm.
    for field in ("gamma", "lr", "hidden", "msr"):
        assert getattr(cpu.algo, field) == getattr(gpu.algo, field)


@pytest.mark.parametrize("algo", ["sac", "her", "ppo"])
def test_the_paper_preset_and_the_small_tasks_have_one_shape(algo):
    for task, preset in (("reach", "paper"), ("vvc", "paper"), ("point", "fast"), ("vvc", "fast")):
        cpu = Experiment.from_preset(algo, task, preset, platform="cpu")
        gpu = Experiment.from_preset(algo, task, preset, platform="tpu")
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
        presets.shape_for("big")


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
