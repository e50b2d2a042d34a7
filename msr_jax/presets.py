"""Named hyper-parameter presets: `preset(algo, family, task, name, msr, platform)`.

`paper`: the paper's Tables 4 and 5 (and, for VVC, the authors' code: SAC
learning_starts 10240, τ 0.005, target entropy −3, tanh activations; PPO GAE
0.95, clip 0.2, vf 0.5, ent 0, grad-norm 0.5, linear lr decay, gSDE). One env, one
gradient step per env step for SAC/HER, as the paper's SB3 runs.
`fast`: the same algorithms with many parallel envs, for wall-clock speed, in one
of two shapes: `cpu` (a few cores: 16 Panda envs and 2 updates per vector step for
SAC/HER; 1024 PPO envs) or `accelerator` (thousands of PPO envs, hundreds of SAC/HER envs
with a matching update-to-data ratio and batch; `ACCELERATOR`), SAC/HER's MSR on Panda on
an eighth of each batch in both (`FAST_MSR`). The
shape follows JAX's backend unless asked for (`msr_jax.runner.devices.shape_for`).
"""

from __future__ import annotations

import dataclasses

from msr_jax.agents.ppo import PPOConfig
from msr_jax.agents.sac import SACConfig
from msr_jax.msr import MSRConfig
from msr_jax.runner.devices import SHAPES

PRESETS = ("fast", "paper")

# The fast preset's accelerator shape per (algo kind, family): what changes from the CPU
# shape. Point keeps its (it is tiny), VVC's PPO its (bound by its host simulator pool).
# VVC's SAC/HER take the authors' update ratio there, one gradient step per env step (16 per
# vector step of 16 aircraft): on an H100 machine HER reached 54.2 % deterministic success at
# ~256k steps with it against 7.8 % with the CPU shape's 4 (2 seeds each;
# benchmarks/results/vvc_ab-her-nvidia-h100-80gb-hbm3.json). On 2 CPU cores a gradient step on
# VVC's batch of 1024 takes ~30 ms, so 16 a vector step are 4x the CPU shape's wall time per env
# step (docs/tasks.md, row 14).
ACCELERATOR = {
    ("ppo", "panda"): dict(num_envs=4096, n_steps=32, minibatch_size=16_384, chunk_steps=4096 * 32 * 8),
    ("sac", "panda"): dict(num_envs=512, updates_per_step=8, batch_size=2048, learning_starts=10_240,
                           chunk_steps=512 * 200),
    ("sac", "vvc"): dict(updates_per_step=16),
}
# MSR in the fast preset's SAC/HER on Panda, both shapes: the paper's N = 16 perturbations on an
# unbiased eighth of each batch (CPU 32 of 256 rows, accelerator 256 of 2048, the paper's batch;
# drawn afresh every gradient step; the per-sample hinge is a mean over rows, so the expected loss
# and gradient are the whole batch's). MSR's cost grows with its (N + 1) x rows policy rows: on 2
# cores the whole batch (4,352 rows) made MSR-HER 3.7x slower than HER on Reach, 544 rows 1.5x
# (chunks timed side by side, benchmarks/results/msr_cpu-reach-cpu-2core.json); in the accelerator
# shape the whole batch is 4.15x HER's FLOPs per vector step, the eighth 1.40x (XLA's count,
# msr_cpu-reach-cpu-2core-accelerator.json). The eighth keeps the whole batch's continuity effect:
# after 128k steps the grid D_KL is 0.71x HER's with it (3 seeds) and 0.72x with the whole batch
# (seed 0; msr_continuity-reach-cpu-2core.json); at the CPU shape's own 400k steps, where HER's has
# grown to 1.62, 0.32x (3 seeds, msr_continuity-reach-cpu-2core-400k.json).
FAST_MSR = {("sac", "panda"): dict(batch_fraction=0.125)}
# Env steps per seed of the accelerator shape, per (algo, task). GC-PPO on Push, one H100 seed:
# 55 % deterministic success at 21M steps, 79 % at 41M in 216 s of training (the paper 66.90 %;
# benchmarks/results/ppo-push-nvidia-h100-80gb-hbm3-40m/).
ACCELERATOR_STEPS = {("ppo", "reach"): 10_000_000, ("ppo", "push"): 40_000_000, ("sac", "reach"): 1_500_000,
                     ("her", "reach"): 1_500_000, ("sac", "push"): 10_000_000, ("her", "push"): 10_000_000}


def _ppo(family: str, name: str) -> PPOConfig:
    if family == "vvc":
        cfg = PPOConfig(hidden=(128, 128), gamma=0.995, minibatch_size=4096, n_steps=512, anneal_lr=True,
                        epochs=5, num_envs=64, total_steps=200_000_000, chunk_steps=64 * 512)
    else:
        cfg = PPOConfig(hidden=(256, 256), gamma=0.95, minibatch_size=512, n_steps=512, epochs=5,
                        num_envs=16, total_steps=10_000_000, chunk_steps=16 * 512 * 8)
    if name == "paper":
        # VVC: the authors' PPO explores with gSDE (docs/tasks.md); Table 5's n_steps stays
        return dataclasses.replace(cfg, use_sde=True) if family == "vvc" else cfg
    if family == "point":
        return dataclasses.replace(cfg, hidden=(64, 64), num_envs=64, n_steps=64,
                                   minibatch_size=1024, total_steps=200_000, chunk_steps=32_768)
    return dataclasses.replace(cfg, num_envs=1024, n_steps=64, minibatch_size=8192, chunk_steps=1024 * 64 * 4)


def _sac(family: str, task: str, name: str, her: bool) -> SACConfig:
    if family == "vvc":
        cfg = SACConfig(hidden=(128, 128), activation="tanh", gamma=0.995, batch_size=1024,
                        buffer_size=200_000, learning_starts=10_240, tau=0.005, target_entropy=-3.0,
                        num_envs=1, updates_per_step=1, total_steps=500_000 if her else 1_000_000,
                        chunk_steps=10_000, her=her)
    else:
        steps = (50_000 if task == "reach" else 1_000_000) if her else 1_000_000
        cfg = SACConfig(hidden=(256, 256), gamma=0.95, batch_size=256, buffer_size=200_000,
                        learning_starts=100, num_envs=1, updates_per_step=1, total_steps=steps,
                        chunk_steps=5_000, her=her)
    if name == "paper":
        return cfg
    if family == "point":
        return dataclasses.replace(cfg, hidden=(64, 64), num_envs=8, updates_per_step=1, init_alpha=0.1,
                                   learning_starts=1_000, total_steps=40_000, chunk_steps=4_000)
    if family == "panda":
        # 16 envs, 2 gradient steps per vector step: an update-to-data ratio of 1/8
        # that keeps a 2-core CPU busy on learning rather than waiting on physics.
        return dataclasses.replace(cfg, num_envs=16, updates_per_step=2, learning_starts=2_000,
                                   init_alpha=0.1, total_steps=400_000 if task == "reach" else 2_000_000,
                                   chunk_steps=16 * 1_000)
    # VVC: 16 envs of the JSBSim pool; a chunk of 500 vector steps (8,000 env steps) is under a minute
    # on 2 cores (tests/test_presets.py bounds every CPU chunk).
    return dataclasses.replace(cfg, num_envs=16, updates_per_step=4, learning_starts=10_240,
                               chunk_steps=16 * 500)


def preset(algo: str, family: str, task: str, name: str = "fast", msr: MSRConfig = MSRConfig(),
           shape: str = "cpu"):
    """The config of `algo` ("sac", "her", "ppo") on `task` (of preset `family`:
    "point", "panda", "vvc") under preset `name` in `shape` ("cpu" or "accelerator",
    see `msr_jax.runner.devices.shape_for`; the paper preset has one shape), with `msr` nested."""
    if name not in PRESETS:
        raise ValueError(f"preset: must be one of {', '.join(PRESETS)}, got {name!r}")
    if shape not in SHAPES[1:]:
        raise ValueError(f"shape: must be cpu or accelerator, got {shape!r}")
    cfg = _ppo(family, name) if algo == "ppo" else _sac(family, task, name, her=algo == "her")
    kind = "ppo" if algo == "ppo" else "sac"
    if name == "fast" and shape == "accelerator" and (kind, family) in ACCELERATOR:
        cfg = dataclasses.replace(cfg, **ACCELERATOR[kind, family])
        if (algo, task) in ACCELERATOR_STEPS:
            cfg = dataclasses.replace(cfg, total_steps=ACCELERATOR_STEPS[algo, task])
    return dataclasses.replace(cfg, msr=_msr(msr, kind, family, name))


def _msr(msr: MSRConfig, kind: str, family: str, name: str) -> MSRConfig:
    """`msr` with the batch share the preset takes (`FAST_MSR`; the whole batch elsewhere)
    where `msr` leaves it to the preset (None)."""
    if msr.batch_fraction is not None:
        return msr
    own = FAST_MSR.get((kind, family), {}) if name == "fast" else {}
    return dataclasses.replace(msr, **{"batch_fraction": 1.0, **own})
