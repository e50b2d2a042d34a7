"""Our pure-JAX goal tasks as Brax envs, for Brax's own trainers.

    from brax.training.agents.ppo import train as ppo
    from envs.adapters.brax import BraxGoalEnv, wrap_env_fn

    env = BraxGoalEnv.make("reach", backend="mjx", obs="dict")
    make_policy, params, _ = ppo.train(env, num_timesteps=1_000_000, episode_length=env.episode_length,
                                       wrap_env_fn=wrap_env_fn, num_envs=1024)

`BraxGoalEnv` is one env of a task (Brax vmaps it). Its observation is the
observation and the desired goal side by side: a flat vector (`obs="flat"`, what
`sac.train` needs), or a dict (`obs="dict"`, for `ppo.train`) whose 'state' is that
vector (the key Brax's networks read by default) beside 'observation',
'achieved_goal' and 'desired_goal' by name. `pipeline_state` is the task's own
`envs.core.State`; `metrics["success"]` is the task's success flag, so Brax's
`eval/episode_success` is the success rate (success ends an episode: it is counted
once). Like Brax's envs it has no time limit of its own: the trainers' EpisodeWrapper
applies one (`episode_length`, the task's `max_episode_steps`).

`wrap_env_fn` is what Brax's `wrap_env_fn=` takes: Brax's VmapWrapper and
EpisodeWrapper, then `GoalAutoResetWrapper`, which resets an ended episode from a
fresh key, so with a new goal. Brax's own AutoResetWrapper restores the episode's
cached first state, so each env would chase one goal for the whole run.

Building a `BraxGoalEnv` (or calling `wrap_env_fn`) applies `envs.adapters.brax_compat`,
what Brax 0.14.2's trainers need from JAX >= 0.10; importing this module changes nothing.
"""

from __future__ import annotations

import contextlib
import io
import sys

import jax
import jax.numpy as jnp
import numpy as np

from envs.adapters import brax_compat
from envs.core import GoalEnv, JaxGoalTask, VmapGoalEnv

# Without the optional `warp` package, mujoco.mjx (which Brax imports) prints "Failed to import
# warp: ..." and "Failed to import mujoco_warp: ..." on stdout; we drop exactly those lines.
WARP_NOTICES = ("Failed to import warp:", "Failed to import mujoco_warp:")


@contextlib.contextmanager
def _without_warp_notices():
    """stdout as it was, less the lines of `WARP_NOTICES` printed inside the block."""
    captured = io.StringIO()
    with contextlib.redirect_stdout(captured):
        yield
    kept = [line for line in captured.getvalue().splitlines(keepends=True) if not line.startswith(WARP_NOTICES)]
    sys.stdout.write("".join(kept))


with _without_warp_notices():
    from brax.envs.base import Env, State, Wrapper
    from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper

OBS_MODES = ("flat", "dict")


def single_task(env) -> JaxGoalTask:
    """The single-env pure-JAX task of `env` (a `JaxGoalTask`, or the `VmapGoalEnv` of one);
    ValueError in one line for a host-simulated env, which Brax cannot vmap."""
    if isinstance(env, VmapGoalEnv):
        return env.task
    if isinstance(env, JaxGoalTask):
        return env
    if isinstance(env, GoalEnv):
        raise ValueError(f"brax adapter: {type(env).__name__} is a host-simulated batch env; Brax needs a "
                         "pure-JAX task (point, point_sparse, reach, push)")
    raise TypeError(f"brax adapter: needs a JaxGoalTask or a VmapGoalEnv, got {type(env).__name__}")


class BraxGoalEnv(Env):
    """One env of a pure-JAX goal task behind `brax.envs.base.Env` (see the module doc)."""

    def __init__(self, task, obs: str = "flat"):
        if obs not in OBS_MODES:
            raise ValueError(f"BraxGoalEnv: obs must be one of {', '.join(OBS_MODES)}, got {obs!r}")
        brax_compat.apply()  # before Brax's trainers run on it
        self.task = single_task(task)
        self.obs_mode = obs

    @classmethod
    def make(cls, name: str, *, backend: str = "auto", obs: str = "flat", **options) -> BraxGoalEnv:
        """The task `name` of `envs.registry` (options go to its config)."""
        from envs.registry import make_env

        return cls(make_env(name, backend=backend, **options), obs=obs)

    @property
    def episode_length(self) -> int:
        return self.task.max_episode_steps

    @property
    def observation_size(self):
        t = self.task
        if self.obs_mode == "flat":
            return t.obs_dim + t.goal_dim
        return {"state": (t.obs_dim + t.goal_dim,), "observation": (t.obs_dim,), "achieved_goal": (t.goal_dim,),
                "desired_goal": (t.goal_dim,)}

    @property
    def action_size(self) -> int:
        return self.task.action_dim

    @property
    def backend(self) -> str:
        return self.task.physics  # "jax", or "mjx" / "mujoco" for the Panda tasks

    def observe(self, s):
        """Brax's observation of a task state `s`."""
        flat = jnp.concatenate([s.obs, s.desired_goal], axis=-1)
        if self.obs_mode == "flat":
            return flat
        return {"state": flat, "observation": s.obs, "achieved_goal": s.achieved_goal,
                "desired_goal": s.desired_goal}

    def _state(self, s, metrics: dict, info: dict) -> State:
        # Wrappers add their own metrics and info (EvalWrapper's "reward"): carry them on.
        return State(pipeline_state=s, obs=self.observe(s), reward=s.reward.astype(jnp.float32),
                     done=s.terminated.astype(jnp.float32),
                     metrics={**metrics, "success": s.success.astype(jnp.float32)}, info=info)

    def reset(self, rng: jax.Array) -> State:
        return self._state(self.task.reset_one(rng), {}, {})

    def step(self, state: State, action: jax.Array) -> State:
        """One env's step (VmapWrapper batches it), without the task's time limit: EpisodeWrapper
        truncates, as for Brax's envs. An action of another shape is refused; a NaN one too where it
        is a concrete array (inside a jitted program a value cannot be refused: its reward is NaN)."""
        want = (self.action_size,)
        if jnp.shape(action) != want:
            raise ValueError(f"BraxGoalEnv.step: action must have shape {want} (one env's; VmapWrapper batches "
                             f"them), got shape {jnp.shape(action)}")
        if not isinstance(action, jax.core.Tracer) and np.isnan(np.asarray(action, np.float32)).any():
            raise ValueError(f"BraxGoalEnv.step: NaN in the action {np.asarray(action).tolist()}")
        return self._state(self.task.step_one(state.pipeline_state, action), state.metrics, state.info)


def _split_keys(keys: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(carried on, used now) from a batch of raw keys [B, 2]."""
    pairs = jax.vmap(jax.random.split)(keys)
    return pairs[:, 0], pairs[:, 1]


class GoalAutoResetWrapper(Wrapper):
    """Restarts an ended episode with a full reset from a fresh key (so a new goal).

    Like Brax's AutoResetWrapper it keeps the ended step's reward, done and metrics
    (its `info["steps"]` restarts on the next step); the new episode's observation
    replaces `obs`, and `info["final_obs"]` keeps the observation the episode ended in.
    Wraps a batched env (after VmapWrapper): one raw key per env in `info["reset_rng"]`.
    """

    def reset(self, rng: jax.Array) -> State:
        carried, used = _split_keys(rng)
        state = self.env.reset(used)
        state.info["reset_rng"] = carried
        state.info["final_obs"] = state.obs
        return state

    def step(self, state: State, action: jax.Array) -> State:
        if "steps" in state.info:  # EpisodeWrapper counts the new episode from 0
            state.info["steps"] = jnp.where(state.done, jnp.zeros_like(state.info["steps"]), state.info["steps"])
        state = state.replace(done=jnp.zeros_like(state.done))
        nxt = self.env.step(state, action)
        carried, used = _split_keys(state.info["reset_rng"])
        fresh = self.env.reset(used)
        done = nxt.done.astype(bool)

        def pick(new, old):
            return jnp.where(done.reshape(done.shape + (1,) * (new.ndim - done.ndim)), new, old)

        nxt.info["reset_rng"] = carried
        nxt.info["final_obs"] = nxt.obs
        return nxt.replace(pipeline_state=jax.tree.map(pick, fresh.pipeline_state, nxt.pipeline_state),
                           obs=jax.tree.map(pick, fresh.obs, nxt.obs))


def wrap_env_fn(env: Env, episode_length: int | None = None, action_repeat: int = 1,
                randomization_fn=None) -> Wrapper:
    """Brax's training wrappers with the full reset: pass as `ppo.train(..., wrap_env_fn=wrap_env_fn)`
    (or `sac.train`). `episode_length` defaults to the task's."""
    if randomization_fn is not None:
        raise ValueError("wrap_env_fn: our goal tasks have no Brax System to randomise; pass randomization_fn=None")
    brax_compat.apply()  # Brax's trainers call this before `jax.device_put_replicated`, which the shim defines
    if episode_length is None:
        if not isinstance(env.unwrapped, BraxGoalEnv):
            raise ValueError("wrap_env_fn: needs episode_length for an env that is not a BraxGoalEnv")
        episode_length = env.unwrapped.episode_length
    return GoalAutoResetWrapper(EpisodeWrapper(VmapWrapper(env), episode_length, action_repeat))
