"""Our goal tasks as gymnasium envs, for PyTorch-side code (SB3, CleanRL, ...).

    from envs.adapters.gymnasium import GoalVectorEnv, GoalGymEnv

    venv = GoalVectorEnv("reach", num_envs=16)          # gymnasium.vector.VectorEnv
    obs, info = venv.reset(seed=0)                       # obs: dict of [16, ...] arrays
    obs, reward, terminated, truncated, info = venv.step(venv.action_space.sample())
    env = GoalGymEnv("point")                            # one env: a gymnasium.Env

    env = gymnasium.make("msr_jax/Point-v0")             # the same through gymnasium's registry
    venv = gymnasium.make_vec("msr_jax/Reach-v0", num_envs=16)

Observations are the GoalEnv dict of gymnasium-robotics and panda-gym:
`observation`, `achieved_goal`, `desired_goal`. `compute_reward(achieved_goal,
desired_goal, info)` is the task's own reward over any leading batch shape (what
HER relabelling calls).

The vector env resets an ended episode in the same step (`AutoresetMode.SAME_STEP`),
with the infos gymnasium's own `SyncVectorEnv` gives in that mode: the returned
observation starts the new episode; `info["final_obs"]` (an object array, set where
`info["_final_obs"]`) holds the one the episode ended in, and `info["final_info"]`
(set where `info["_final_info"]`) that step's info, `{"is_success": [N], "_is_success": [N]}`.
`info["is_success"]` (with its mask `info["_is_success"]`, all set) is the task's success
flag of the step taken, in every env (where an episode ended, `SyncVectorEnv` would hold
the reset's info there instead; ours keeps the step's, the same as `final_info`'s).

Gymnasium's other habits: a reset that was never given a seed draws fresh entropy
(`np.random.SeedSequence().entropy`, then `np_random_seed`: seeding with it replays that
reset); a seeded reset is deterministic and takes any int >= 0 (hashed to a JAX key by
`SeedSequence`), a negative seed is refused. `step()` needs actions of the declared shape,
`(num_envs, action_dim)` (`(action_dim,)` for the single env), without NaN. A closed env
refuses `step()` and `reset()`; `close()` twice is harmless.

Importing this module registers an id per task for `gymnasium.make` (`GoalGymEnv`) and
`gymnasium.make_vec` (`GoalVectorEnv`, its `vector_entry_point`): `msr_jax/Point-v0`,
`msr_jax/PointSparse-v0`, `msr_jax/Reach-v0`, `msr_jax/Push-v0`, `msr_jax/VVC-v0`. Nothing
is built until one is made; `gymnasium.make("envs.adapters.gymnasium:msr_jax/Point-v0")`
imports this module first.

Each call runs one jitted step of the whole batch (JAX tasks) or one round trip
through the simulator pool (`vvc`); arrays come back as NumPy.
"""

from __future__ import annotations

import operator

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from envs.core import AutoResetGoalEnv, GoalEnv, State


def _goal_env(env, num_envs: int | None, backend: str, options: dict) -> GoalEnv:
    if isinstance(env, GoalEnv):
        return env
    from envs.registry import make_env

    return make_env(env, num_envs=num_envs, backend=backend, **options)


def single_spaces(env: GoalEnv) -> tuple[spaces.Dict, spaces.Box]:
    """(observation space, action space) of one env: unbounded observations, goals in
    float32, actions in [-1, 1] as every task takes them."""
    def box(n):
        return spaces.Box(-np.inf, np.inf, (n,), np.float32)

    obs = spaces.Dict({"observation": box(env.obs_dim), "achieved_goal": box(env.goal_dim),
                       "desired_goal": box(env.goal_dim)})
    return obs, spaces.Box(-1.0, 1.0, (env.action_dim,), np.float32)


def _obs(state: State) -> dict:
    return {"observation": state.obs, "achieved_goal": state.achieved_goal, "desired_goal": state.desired_goal}


def check_seed(seed, who: str) -> int | None:
    """`seed` as gymnasium takes it (None, or an int >= 0 of any size), else a one-line ValueError."""
    if seed is None:
        return None
    try:
        seed = operator.index(seed)  # a Python or NumPy int; not a float, a bool is an int
    except TypeError:
        raise ValueError(f"{who}: seed must be an int >= 0 or None, got {seed!r}") from None
    if seed < 0:
        raise ValueError(f"{who}: seed must be an int >= 0 or None, got {seed}")
    return seed


def seeded(seed: int | None) -> tuple[jax.Array, np.random.Generator, int]:
    """(JAX key, NumPy generator, the seed it records) of `seed`, or of fresh entropy where
    None: gymnasium's `seeding.np_random` over the same `SeedSequence`, whose first two
    uint32 words make the key, so an int of any size folds into one."""
    seq = np.random.SeedSequence(seed)
    hi, lo = (int(w) for w in seq.generate_state(2, np.uint32))
    key = jax.random.fold_in(jax.random.PRNGKey(hi), lo)
    return key, np.random.Generator(np.random.PCG64(seq)), int(seq.entropy)


class GoalVectorEnv(gymnasium.vector.VectorEnv):
    """`num_envs` envs of a task (a name of `envs.registry` or a batched `GoalEnv`).

    `step(actions)` takes exactly `(num_envs, action_dim)` (clipped to [-1, 1]); any other
    shape is refused with a ValueError rather than reshaped, since a transposed or flat
    batch would silently hand one env another's action. A NaN action is refused too,
    naming the envs that got one: it is a bug in the caller's policy, and stepped it would
    leave NaN in the observations for the rest of the episode. A refused step changes nothing.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, env: str | GoalEnv = "point", num_envs: int | None = None, *, backend: str = "auto",
                 owner: str = "GoalVectorEnv", **options):
        self.owner = owner  # the class its errors name (an adapter over this one names itself)
        if num_envs is not None and (isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer))):
            raise ValueError(f"{owner}: num_envs must be an integer >= 1, got {num_envs!r}")
        self.env = _goal_env(env, num_envs, backend, options)
        n = self.env.num_envs or num_envs
        if n is None or n < 1:
            raise ValueError(f"{owner}: needs num_envs >= 1 (the env fixes none), got {num_envs}")
        if self.env.num_envs is not None and num_envs not in (None, self.env.num_envs):
            raise ValueError(f"{owner}: the env is built for {self.env.num_envs} envs, got num_envs={num_envs}")
        self.num_envs = n
        self.single_observation_space, self.single_action_space = single_spaces(self.env)
        self.observation_space = batch_space(self.single_observation_space, n)
        self.action_space = batch_space(self.single_action_space, n)
        auto = AutoResetGoalEnv(self.env)
        self._reset = jax.jit(self.env.reset)
        self._step = jax.jit(auto.step)
        self._reward = jax.jit(self.env.compute_reward)
        self._key: jax.Array | None = None  # set by the first reset: from its seed, else from fresh entropy
        self._state: State | None = None

    def _keys(self):
        self._key, sub = jax.random.split(self._key)
        return jax.random.split(sub, self.num_envs)

    def _check_open(self, call: str) -> None:
        if self.closed:
            raise RuntimeError(f"{self.owner}: {call}() after close()")

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._check_open("reset")
        seed = check_seed(seed, self.owner)
        if seed is not None or self._key is None:  # unseeded later: the stream goes on, as gymnasium's
            self._key, self._np_random, self._np_random_seed = seeded(seed)
        self._state = self._reset(self._keys())
        return jax.device_get(_obs(self._state)), {}

    def _actions(self, actions) -> np.ndarray:
        a = np.asarray(actions, np.float32)
        want = (self.num_envs, self.env.action_dim)
        if a.shape != want:
            raise ValueError(f"{self.owner}: actions must have shape {want} (num_envs, action_dim), "
                             f"got {a.shape}")
        nan = np.isnan(a).any(axis=1)
        if nan.any():
            raise ValueError(f"{self.owner}: NaN in the actions of envs {np.flatnonzero(nan).tolist()}")
        return np.clip(a, -1.0, 1.0)

    def step(self, actions):
        self._check_open("step")
        if self._state is None:
            raise RuntimeError(f"{self.owner}: call reset() before step()")
        actions = jnp.asarray(self._actions(actions))
        before = self._state
        self._state = self._step(before, actions, self._keys())
        s, desired = jax.device_get((self._state, before.desired_goal))
        terminated, truncated = np.asarray(s.terminated, bool), np.asarray(s.truncated, bool)
        success = np.asarray(s.success, bool)
        info = {"is_success": success, "_is_success": np.ones(self.num_envs, bool)}
        done = terminated | truncated
        if done.any():
            # as SyncVectorEnv's same-step autoreset: final_obs one object per env, final_info
            # the ended step's info batched into arrays with a mask per key
            final = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(done):
                final[i] = {"observation": s.final_obs[i], "achieved_goal": s.final_achieved_goal[i],
                            "desired_goal": desired[i]}
            info["final_obs"], info["_final_obs"] = final, done
            info["final_info"] = {"is_success": np.where(done, success, False), "_is_success": done.copy()}
            info["_final_info"] = done.copy()
        return _obs(s), np.asarray(s.reward, np.float32), terminated, truncated, info

    def compute_reward(self, achieved_goal, desired_goal, info=None) -> np.ndarray:
        """The task's reward of `achieved_goal` for `desired_goal` ([..., G] each, the same shape)."""
        achieved, desired = np.asarray(achieved_goal, np.float32), np.asarray(desired_goal, np.float32)
        g = self.env.goal_dim
        if achieved.shape != desired.shape or achieved.shape[-1:] != (g,):
            raise ValueError(f"{self.owner}.compute_reward: achieved_goal and desired_goal must have one shape "
                             f"[..., {g}], got {achieved.shape} and {desired.shape}")
        return np.asarray(self._reward(jnp.asarray(achieved), jnp.asarray(desired)))

    def close_extras(self, **kwargs) -> None:
        self.env.close()


class GoalGymEnv(gymnasium.Env):
    """One env of a task as a `gymnasium.Env` (what `gymnasium.utils.env_checker` and
    single-env code take); the episode ends on success (terminated) or the time limit (truncated).

    `step(action)` takes exactly `(action_dim,)` and refuses NaN, as `GoalVectorEnv` does."""

    metadata = {"render_modes": []}

    def __init__(self, env: str | GoalEnv = "point", *, backend: str = "auto", **options):
        self._vec = GoalVectorEnv(env, 1, backend=backend, **options)
        self.observation_space = self._vec.single_observation_space
        self.action_space = self._vec.single_action_space

    def _check_open(self, call: str) -> None:
        if self._vec.closed:
            raise RuntimeError(f"{type(self).__name__}: {call}() after close()")

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._check_open("reset")
        seed = check_seed(seed, type(self).__name__)
        fresh = seed is None and self._vec._key is None
        super().reset(seed=seed)
        # never seeded: the task draws from the entropy gymnasium just drew, so one np_random_seed replays both
        if fresh:
            seed = self.np_random_seed if self.np_random_seed >= 0 else None  # -1: np_random was set by hand
        obs, _ = self._vec.reset(seed=seed)
        return {k: v[0] for k, v in obs.items()}, {}

    def step(self, action):
        self._check_open("step")
        a = np.asarray(action, np.float32)
        if a.shape != self.action_space.shape:
            raise ValueError(f"{type(self).__name__}: action must have shape {self.action_space.shape} (action_dim,), "
                             f"got {a.shape}")
        if np.isnan(a).any():
            raise ValueError(f"{type(self).__name__}: NaN in the action {a.tolist()}")
        obs, reward, terminated, truncated, info = self._vec.step(a[None])
        if terminated[0] or truncated[0]:
            obs = info["final_obs"][0]  # a single env hands back where the episode ended
        else:
            obs = {k: v[0] for k, v in obs.items()}
        return (obs, float(reward[0]), bool(terminated[0]), bool(truncated[0]),
                {"is_success": bool(info["is_success"][0])})

    def compute_reward(self, achieved_goal, desired_goal, info=None):
        return self._vec.compute_reward(achieved_goal, desired_goal, info)

    def close(self):
        self._vec.close()


# gymnasium ids of our tasks: registering stores two entry-point strings; nothing is imported or built
GYM_IDS = {"point": "msr_jax/Point-v0", "point_sparse": "msr_jax/PointSparse-v0", "reach": "msr_jax/Reach-v0",
           "push": "msr_jax/Push-v0", "vvc": "msr_jax/VVC-v0"}


def _register() -> None:
    for task, env_id in GYM_IDS.items():
        if env_id not in gymnasium.registry:  # a reload registers nothing twice
            gymnasium.register(env_id, entry_point=f"{__name__}:GoalGymEnv",
                               vector_entry_point=f"{__name__}:GoalVectorEnv", kwargs={"env": task})


_register()
