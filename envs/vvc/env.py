"""`VVCEnv`: the batched VVC goal env (GoalEnv interface) on a pool of JSBSim F-16s.

Every `reset`, `step` and `step_autoreset` is exactly ONE ordered host callback
(`HostPool.jax_step`), so the env runs inside jit / lax.scan like any JAX env. Split
over a mesh (`split_over`, data parallel), it is one callback per device, into a pool
of that device's aircraft in the process owning the device.
The host only flies the aircraft; goals, reward, success and the termination
rules are JAX (`envs.vvc.task`), and goals are sampled from the jax keys, so a
run is a deterministic function of its keys whatever the worker count.

Auto-reset without a second callback: every reset of the F-16 returns the same
trimmed state, so when an episode ends `step_autoreset` starts the new one
right away in JAX from that known initial state (computed once in this
process) and marks the env `needs_reset`; the host resets that aircraft at the
start of the next callback, just before stepping it.

Seeds: built for S seeds (`num_seeds`), the pool flies S × `num_envs` aircraft and the env is
vmapped over the seeds like a JAX env; each step of all of them is still one callback
(`envs.host_bridge`), so S seeds' learners are one program that waits on the simulators once.

A worker that dies or hangs is restarted by the pool; its envs come back at the
initial state. Their episode is cut: the transition is reported as truncated
(`sim.restarted` True, reward = the dense reward of the pre-step state,
final_obs = the pre-step observation) and a new episode starts (with a fresh
goal in `step_autoreset`, the same goal in `step`).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Literal

import jax
import jax.numpy as jnp

from envs.core import GoalEnv, GoalSpec, State
from envs.vvc import task
from envs.vvc.jsbsim_sim import F16Config, F16SimFactory, initial_result

__all__ = ["FLYCRAFT", "VVCConfig", "VVCEnv", "VVCSemantics"]


# The box the networks map goals from to [-1, 1]: the goal box itself, or FlyCraft's bounds
# (v [0, 1000] m/s, μ ±90°, χ ±180°), where one ε' step is 10-20× smaller as the network sees it.
GOAL_INPUTS = {"goal_box": (task.GOAL_LOW, task.GOAL_HIGH),
               "flycraft": (task.FLYCRAFT_GOAL_LOW, task.FLYCRAFT_GOAL_HIGH)}


@dataclasses.dataclass(frozen=True)
class VVCSemantics:
    """Where our VVC and the authors' FlyCraft + SB3 code differ in what is learnt (docs/tasks.md
    measures each): the defaults are ours, `FLYCRAFT` the authors'."""

    timeout: Literal["truncate", "terminate"] = "truncate"
    """The time limit: truncate at step 400 (bootstrapped), or terminate at step 399 as FlyCraft does."""
    relabel: Literal["task", "sb3", "sb3_scaled"] = "task"
    """HER's relabelled rows: the task's rules for the new goal, SB3's (dense reward, stored done), or
    SB3's on FlyCraft's [0, 1]-scaled goals, as the authors' runs computed them (a bug, kept to reproduce)."""
    goal_input: Literal["goal_box", "flycraft"] = "goal_box"
    """The box the networks map goals from to [-1, 1]: the goal box, or FlyCraft's goal bounds."""

    def __post_init__(self):
        for name, allowed in (("timeout", task.TIMEOUTS), ("relabel", task.RELABELS), ("goal_input", GOAL_INPUTS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"--vvc.{name.replace('_', '-')}: must be one of {', '.join(allowed)}, "
                                 f"got {getattr(self, name)!r}")


FLYCRAFT = VVCSemantics(timeout="terminate", relabel="sb3", goal_input="flycraft")


@dataclasses.dataclass(frozen=True)
class VVCConfig:
    num_envs: int = 16
    # worker processes; None = $VVC_WORKERS where set (a machine's choice, e.g. for several runs
    # sharing its cores), else os.cpu_count(); at most num_envs
    num_workers: int | None = None
    step_timeout: float = 60.0  # s before a silent worker counts as hung and is restarted
    # flight
    altitude_m: float = 5000.0
    speed_mps: float = 200.0
    heading_deg: float = 0.0
    sim_hz: int = 120
    agent_hz: int = 10
    # task rules
    max_episode_steps: int = 400
    gamma: float = 0.995
    termination_reward: str = "add"  # "add" to the dense reward (FlyCraft) or "replace" it
    semantics: VVCSemantics = VVCSemantics()

    def __post_init__(self):
        if self.num_workers is None and os.environ.get("VVC_WORKERS"):
            workers = os.environ["VVC_WORKERS"]
            if not workers.isdigit():
                raise ValueError(f"VVC_WORKERS: must be a count of worker processes, got {workers!r}")
            object.__setattr__(self, "num_workers", int(workers))
        if self.num_envs <= 0:
            raise ValueError(f"vvc: num_envs must be > 0, got {self.num_envs}")
        if self.num_workers is not None and self.num_workers <= 0:
            raise ValueError(f"vvc: num_workers must be > 0, got {self.num_workers}")
        if self.max_episode_steps <= 0:
            raise ValueError(f"vvc: max_episode_steps must be > 0, got {self.max_episode_steps}")
        self.rules  # noqa: B018 - the property validates gamma and termination_reward
        self.sim  # noqa: B018 - the property validates the rates

    @property
    def sim(self) -> F16Config:
        return F16Config(
            altitude_m=self.altitude_m,
            speed_mps=self.speed_mps,
            heading_deg=self.heading_deg,
            sim_hz=self.sim_hz,
            agent_hz=self.agent_hz,
        )

    @property
    def rules(self) -> task.VVCRules:
        return task.VVCRules(max_episode_steps=self.max_episode_steps, gamma=self.gamma,
                             termination_reward=self.termination_reward, timeout=self.semantics.timeout,
                             relabel=self.semantics.relabel)


def _where(mask, a, b):
    return jax.tree.map(lambda x, y: jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim)), x, y), a, b)


class VVCEnv(GoalEnv):
    """Batched VVC env of `config.num_envs` aircraft per seed, `num_seeds` seeds in one pool; see the
    module doc."""

    obs_dim = 8
    goal_dim = 3
    action_dim = 3
    terminate_on_success = True
    host_pool = True  # the aircraft fly in worker processes: their state is not checkpointed
    autoresets = True  # `step_autoreset` restarts episodes without a second callback

    def __init__(self, config: VVCConfig = VVCConfig(), mesh=None, num_seeds: int = 1):
        if num_seeds < 1:
            raise ValueError(f"vvc: num_seeds must be >= 1, got {num_seeds}")
        self.config = config
        self.mesh = mesh  # the "data" mesh the batch is split over (`split_over`), or None
        self.num_envs = config.num_envs  # per seed
        self.num_seeds = num_seeds  # the seeds a vmap steps at once, all in one pool
        self.max_episode_steps = config.max_episode_steps
        self.rules = config.rules
        self.spec = GoalSpec(
            goal_low=task.GOAL_LOW,
            goal_high=task.GOAL_HIGH,
            distance_threshold=task.DELTA,
            msr_epsilon=task.MSR_EPSILON,
            grid_dims=(1, 2),
            grid_multipliers=(0.01, 0.1, 1.0),
            input_box=GOAL_INPUTS[config.semantics.goal_input],
        )
        self._pool = None
        self._shards = None  # with a mesh: one pool per device of this process, None for the others'
        self._initial = None
        self._twins = []  # from `split_over`; closed with this env

    # -- resources

    @property
    def pool(self):
        """The HostPool of every seed's aircraft, started on first use (at trace time of the first
        reset/step)."""
        if self._pool is None or self._pool.closed:
            from envs.hostpool import HostPool

            self._pool = HostPool(
                F16SimFactory(self.config.sim),
                self.num_envs * self.num_seeds,
                num_workers=self.config.num_workers,
                step_timeout=self.config.step_timeout,
                worker_env={"JSBSIM_DEBUG": "0"},
            )
        return self._pool

    def split_over(self, mesh) -> VVCEnv:
        """A twin whose batch is split over `mesh`'s devices: each process flies its own devices'
        aircraft, in a pool per device (this process's workers shared among them). Itself where the
        env holds several seeds: they share one pool, whose callback is one device's program."""
        if mesh is None or mesh.size == 1 or self.num_seeds > 1:  # several seeds: one pool, one device
            return self
        if self.num_envs % mesh.size:
            raise ValueError(f"vvc: num_envs={self.num_envs} does not split over {mesh.size} devices")
        self._twins.append(VVCEnv(self.config, mesh))
        return self._twins[-1]

    def _shard_pools(self) -> list:
        """The pool of each mesh device this process owns (None for another process's), started
        on first use."""
        if self._shards is None or any(p is not None and p.closed for p in self._shards):
            from envs.hostpool import HostPool

            mine = [d.process_index == jax.process_index() for d in self.mesh.devices.flat]
            workers = max(1, (self.config.num_workers or os.cpu_count() or 1) // sum(mine))
            self._shards = [HostPool(F16SimFactory(self.config.sim), self.num_envs // self.mesh.size,
                                     num_workers=workers, step_timeout=self.config.step_timeout,
                                     worker_env={"JSBSIM_DEBUG": "0"}) if m else None for m in mine]
        return self._shards

    def _host_call(self, actions, reset_mask, seeds, step_mask=None) -> dict:
        """The pool's batched step: one callback, or one per device of the mesh (`split_over`)."""
        if self.mesh is None:
            return self.pool.jax_step(actions, reset_mask, seeds, step_mask)
        from envs.host_bridge import split_jax_step

        return split_jax_step(self._shard_pools(), self.mesh, actions, reset_mask, seeds, step_mask)

    @property
    def initial(self) -> dict:
        """Host result of a reset (the trimmed start), computed once in this process."""
        if self._initial is None:
            self._initial = initial_result(self.config.sim)
        return self._initial

    def _pools(self) -> list:
        """Every HostPool this env and its twins started."""
        mine = [p for p in [self._pool, *(self._shards or [])] if p is not None]
        return mine + [p for twin in self._twins for p in twin._pools()]

    def fault_counts(self) -> dict | None:
        from envs.hostpool import fault_counts

        return fault_counts(self._pools())

    def close(self) -> None:
        for pool in [self._pool, *(self._shards or [])]:
            if pool is not None:
                pool.close()
        for twin in self._twins:
            twin.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- goal functions (pure; HER relabels with them)

    def compute_reward(self, achieved_goal, desired_goal):
        return task.compute_reward(achieved_goal, desired_goal)

    def is_success(self, achieved_goal, desired_goal):
        return task.is_success(achieved_goal, desired_goal, self.rules.v_threshold, self.rules.angle_threshold)

    def termination_info(self, state: State):
        return state.sim.termination

    def relabel(self, achieved_goal, old_goal, new_goal, reward, terminated, success, info):
        return task.relabel(self.rules, achieved_goal, old_goal, new_goal, reward, info, terminated)

    # -- episodes

    def _check_batch(self, n: int) -> None:
        if n != self.num_envs:
            raise ValueError(f"vvc: this env has num_envs={self.num_envs} aircraft, got a batch of {n}")

    def _goals_and_seeds(self, keys):
        self._check_batch(keys.shape[0])
        pairs = jax.vmap(lambda k: jax.random.split(k, 2))(keys)
        goals = jax.vmap(task.sample_goal)(pairs[:, 0])
        seeds = jax.vmap(lambda k: jax.random.bits(k, (), jnp.uint32))(pairs[:, 1])
        return goals, seeds

    def reset(self, keys: jax.Array) -> State:
        goals, seeds = self._goals_and_seeds(keys)
        B = self.num_envs
        host = self._host_call(jnp.zeros((B, 3), jnp.float32), jnp.ones((B,), bool), seeds, jnp.zeros((B,), bool))
        return task.initial_state(self.rules, host["raw"], host["nz"], goals, seeds)

    def _host_step(self, state: State, action):
        self._check_batch(action.shape[0])
        host = self._host_call(action, state.sim.needs_reset, state.sim.reset_seed)
        nxt = task.transition(self.rules, state, host["raw"], host["nz"], host["crashed"], host["ok"])
        return host, nxt

    def _cut(self, state: State, out: State, nxt: State, restarted) -> State:
        """Report the transition of restarted envs as a truncation of the pre-step state."""
        stay = self.compute_reward(state.achieved_goal, state.desired_goal)
        return out.replace(
            reward=jnp.where(restarted, stay, nxt.reward),
            terminated=nxt.terminated & ~restarted,
            truncated=nxt.truncated | restarted,
            success=nxt.success & ~restarted,
            final_obs=jnp.where(restarted[:, None], state.obs, nxt.obs),
            final_achieved_goal=jnp.where(restarted[:, None], state.achieved_goal, nxt.achieved_goal),
            sim=out.sim.replace(termination=jnp.where(restarted, task.NONE, nxt.sim.termination), restarted=restarted),
        )

    def step(self, state: State, action: jax.Array, reset_keys: jax.Array | None = None) -> State:
        """One agent step (never resets; ended episodes keep flying; `step_autoreset` restarts them)."""
        self._no_restart(reset_keys)
        host, nxt = self._host_step(state, action)
        restarted = host["restarted"]
        fresh = task.initial_state(self.rules, host["raw"], host["nz"], state.desired_goal, state.sim.reset_seed)
        return self._cut(state, _where(restarted, fresh, nxt), nxt, restarted)

    def step_autoreset(self, state: State, action: jax.Array, reset_keys: jax.Array) -> State:
        """Step, and start a new episode (new goal from `reset_keys`) where one ended.

        Same contract as `envs.core.AutoResetGoalEnv.step`: `obs` is the new
        episode's, `final_obs` the one the old episode ended in; `reward`,
        `terminated`, `truncated`, `success` and `sim.termination` describe the
        transition that just happened.
        """
        host, nxt = self._host_step(state, action)
        restarted = host["restarted"]
        goals, seeds = self._goals_and_seeds(reset_keys)
        B = self.num_envs
        init_raw = jnp.broadcast_to(jnp.asarray(self.initial["raw"], jnp.float32), (B, 8))
        init_nz = jnp.full((B,), float(self.initial["nz"]), jnp.float32)
        # restarted envs were reset by the pool already; the others are reset at the next call
        raw = jnp.where(restarted[:, None], host["raw"], init_raw)
        nz = jnp.where(restarted, host["nz"], init_nz)
        fresh = task.initial_state(self.rules, raw, nz, goals, seeds, needs_reset=~restarted)
        done = nxt.done | restarted
        out = _where(done, fresh, nxt)
        return self._cut(state, out, nxt, restarted)
