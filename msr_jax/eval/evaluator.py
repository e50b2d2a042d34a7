"""The paper's evaluation as the run loop drives it: the same episodes, goals and
numbers as `reference.evaluate_full` (the tests' oracle), in a fraction of its compile
and run time; the metrics both compute are `msr_jax.eval.metrics`.

`evaluate_full` is one jitted program holding four rollouts (sampled goals,
the achievable-goal search, the trajectories on achievable goals, their
adjacent grids), each a separate instance of the env's step to compile (MJX's
is large), run at small batches inside `while_loop` and `lax.map`. Here ONE
compiled rollout of a fixed batch of episodes serves all of them; a short host
loop feeds it keys and goals and stops the achievable-goal search as soon as
every seed has its goals. The small pieces (the per-cell KL, the summaries)
are their own programs. `compile(params)` builds every program ahead of time, at the
shapes a call of this size gives them (`_planned`); the run loop (`msr_jax.runner.loop`) does it
in a background thread while training runs, so the final evaluation only executes.

Everything is vmapped over a leading seed axis (a host pool's seeds step in one callback),
and the batch is the env's own where it has a fixed one (`GoalEnv.num_envs`).
"""

from __future__ import annotations

import copy
import math
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from msr_jax.agents.common import seed_map
from msr_jax.eval import attack, metrics
from msr_jax.eval.metrics import EvalConfig
from msr_jax.worst_case import offset_box, worst_case_goals

# Episodes per rollout call where the caller gives none (the run loop gives its shape's,
# msr_jax.runner.devices.DEVICE_DEFAULTS).
DEFAULT_BATCH = 1024
# The programs compiled ahead compile without XLA:GPU's autotuning, which runs candidate kernels on
# the device the training chunks use: on one H100 the evaluation ran as fast without it (3.0-4.1 s
# against 3.7-4.5 s) and its background compilation took less long (default_runs-reach-nvidia-
# h100-80gb-hbm3-eval-*.json). A no-op on other backends.
COMPILER_OPTIONS = {"xla_gpu_autotune_level": 0}


class Evaluator:
    """`Evaluator(env, act, policy_dist, EvalConfig(...))(params, keys) -> (results, grids)`.

    `params` and `keys` lead with the seed axis; `results` maps each metric of
    `evaluate_full` (or of `evaluate_policy` when `num_goals` is 0) to its value per
    seed; `grids[m]` holds the adjacent grids of multiplier m (None without goals).
    `timings` gives the seconds of the last call, per part.
    """

    def __init__(self, env, act: Callable, policy_dist: Callable, config: EvalConfig):
        self.env, self.act, self.policy_dist, self.config = env, act, policy_dist, config
        self.num_episodes, self.num_goals = int(config.num_episodes), int(config.num_goals)
        self.multipliers, self.size = tuple(config.multipliers), int(config.size)
        self.goal_batch = int(config.goal_batch)
        self.max_tries = 10 * self.num_goals if config.max_tries is None else int(config.max_tries)
        self.batch = env.num_envs or int(config.batch or DEFAULT_BATCH)
        self.dims = tuple(env.spec.grid_dims if config.dims is None else config.dims)
        self.kl_direction = config.kl_direction
        # The worst-case neighbour of each achievable goal (0 steps: the grid alone), and from it
        # the return attack through `gradient_env` (the env's differentiable form; None: where the
        # env is differentiable as simulated).
        self.worst_steps, self.worst_restarts = int(config.worst_steps), int(config.worst_restarts)
        return_attack = env.differentiable if config.return_attack is None else config.return_attack
        self.gradient_env = env.gradient_env() if return_attack and self.worst_steps else None
        if return_attack and self.worst_steps and self.gradient_env is None:
            raise ValueError(f"return_attack: {type(env).__name__} has no differentiable form (its physics runs "
                             "on the host, which jax.grad cannot go through)")
        self.timings: dict = {}
        self._compiled: dict = {}
        self.compile_seconds: dict = {}  # program key -> its lowering's and XLA compile's seconds in `compile`
        self._thread: threading.Thread | None = None
        self.on_call: Callable | None = None  # (rollout calls so far, None): progress
        self._calls = 0
        self._programs: dict = {}
        self._rollout = self._program("rollout", self._rollout_one)

    @property
    def planned_episodes(self) -> int:
        """Episodes per seed at most: the sampled ones, then per achievable goal one to find it and,
        per grid multiplier, the grid's cells, the worst-case neighbour's and the return attack's."""
        searched = (self.worst_steps > 0) * (1 + (self.gradient_env is not None))
        return self.num_episodes + self.num_goals * (1 + (self.size**2 + searched) * len(self.multipliers))

    def resized(self, num_episodes: int, num_goals: int) -> Evaluator:
        """The same evaluation with fewer episodes and goals, sharing the compiled programs
        (the periodic evaluation during training)."""
        other = copy.copy(self)
        other.num_episodes, other.num_goals, other.max_tries = int(num_episodes), int(num_goals), 10 * int(num_goals)
        other.timings, other.on_call = {}, None
        other.worst_steps, other.gradient_env = 0, None  # the periodic rows track the grid's numbers only
        return other

    # -- the programs (per seed; seed_map adds the seed axis)

    def _program(self, name, fn, *static):
        """The seed-mapped `fn` with `static` arguments bound, jitted once per `static`; a call
        runs the executable compiled ahead of time for its arguments' shapes where there is one."""
        key = (name, *static)
        if key not in self._programs:
            self._programs[key] = jax.jit(seed_map(partial(fn, *static) if static else fn))
        jitted = self._programs[key]

        def call(*args):
            compiled = self._compiled.get(key)
            if compiled is not None and compiled[0] == _signature(args):
                return compiled[1](*args)
            return jitted(*args)

        call.key, call.jitted = key, jitted
        return call

    def _rollout_one(self, params, keys, goals, given):
        """Episodes from `env.reset(keys)`, on `goals` where `given` (else the reset's own)."""
        env = self.env
        state = env.reset(keys)
        goals = jnp.where(given[:, None], jnp.asarray(goals, state.desired_goal.dtype), state.desired_goal)
        success = jnp.where(given, env.is_success(state.achieved_goal, goals), state.success)
        ep = metrics.scan_episodes(env, self.act, params, state.replace(desired_goal=goals, success=success), True)
        ep["goal"] = goals
        return ep

    def _keys_one(self, key):
        """(episode keys [E], achievable-goal candidate keys [R·n], placeholder keys [n]), as
        `evaluate_full` (or, without goals, `evaluate_policy`) splits them from `key`."""
        if self.num_goals == 0:
            return jax.random.split(key, self.num_episodes), jax.random.split(key, 0), jax.random.split(key, 0)
        k_eval, k_goal = jax.random.split(key)
        n = self.num_goals
        rounds = max(1, math.ceil(self.max_tries / n))
        k_buf, k = jax.random.split(k_goal)

        def round_keys(k, _):
            k, sub = jax.random.split(k)
            return k, jax.random.split(sub, n)

        _, cand = jax.lax.scan(round_keys, k, None, length=rounds)
        return (jax.random.split(k_eval, self.num_episodes), cand.reshape((rounds * n,) + cand.shape[2:]),
                jax.random.split(k_buf, n))

    def _keys_program(self):
        """`_keys_one` for this evaluator's sizes (a resized one has its own)."""
        return self._program(f"keys-{self.num_episodes}-{self.num_goals}-{self.max_tries}", self._keys_one)

    def _kl_chunks(self, n: int) -> int:
        """How many chunks of `goal_batch` goals `_kl_one` takes `n` goals in."""
        return -(-n // max(1, min(self.goal_batch, n)))

    def _grid_one(self, multiplier, goals):
        return jax.vmap(lambda g: metrics.adjacent_grid(g, self.env.spec, multiplier, self.size, self.dims)[0])(goals)

    def _kl_one(self, n_chunks, params, obs, alive, goals, grid):
        """`cell_kl` in chunks of `goal_batch` goals, as `continuity_metrics` runs it."""
        gb = self.goal_batch
        n = goals.shape[0]
        idx = jnp.minimum(jnp.arange(n_chunks * gb), n - 1).reshape(n_chunks, gb)
        xs = (jnp.moveaxis(obs[:, idx], 1, 0), jnp.moveaxis(alive[:, idx], 1, 0), goals[idx], grid[idx])
        kl = jax.lax.map(lambda x: metrics.cell_kl(self.policy_dist, params, *x, self.kl_direction), xs)
        return kl.reshape(n_chunks * gb, -1)[:n]

    def _worst_one(self, multiplier, params, obs, alive, goals):
        """(ε* `[n, G]`, its KL `[n]`) of each goal over its trajectory's states, ε in the box
        ±multiplier·δ on every goal dimension; the starts are fixed, so a re-evaluation agrees."""
        spec = self.env.spec
        found = worst_case_goals(self.policy_dist, params, jnp.moveaxis(obs, 0, 1), goals,
                                 multiplier * jnp.asarray(spec.distance_threshold, jnp.float32),
                                 steps=self.worst_steps, restarts=self.worst_restarts, key=jax.random.PRNGKey(0),
                                 goal_low=spec.goal_low, goal_high=spec.goal_high, mask=alive.T,
                                 direction=self.kl_direction)
        return found.epsilon, found.kl

    def _attack_one(self, multiplier, params, keys, goals, eps0):
        """ε `[n, G]` of the return attack from `eps0`, each goal's episode from its own reset,
        differentiated through `gradient_env`."""
        env = self.gradient_env
        spec = env.spec
        lo, hi = offset_box(goals, multiplier * jnp.asarray(spec.distance_threshold, jnp.float32), spec.goal_low,
                            spec.goal_high)
        state = env.reset(keys).replace(desired_goal=goals)
        return attack.return_attack(env, self.act, params, state, eps0, (lo, hi), self.worst_steps)

    def _summary_one(self, multiplier, kl, gap, succ, valid):
        axes = metrics.grid_axes(self.env.spec, multiplier, self.size, self.dims)
        return metrics.grid_summary(kl, gap, succ, valid, axes, self.size)

    # -- running them

    def _episodes(self, params, keys, goals=None):
        """All episodes of `keys` `[S, N]` (and `goals` `[S, N, G]`) in calls of `batch`,
        padded with the last episode; the outputs' episode axis is N again."""
        S, N = keys.shape[:2]
        B = self.batch
        if goals is None:
            goals, given = jnp.zeros((S, N, self.env.goal_dim), jnp.float32), jnp.zeros((S, N), bool)
        else:
            given = jnp.ones((S, N), bool)
        parts = []
        for lo in range(0, N, B):
            idx = np.minimum(np.arange(lo, lo + B), N - 1)
            parts.append(self._rollout(params, keys[:, idx], goals[:, idx], given[:, idx]))
            self._calls += 1
            if self.on_call is not None:
                self.on_call(self._calls, None)
        ep = {}
        for k in parts[0]:
            axis = 2 if k in TRAJECTORY else 1  # [S, T, B, ...] or [S, B, ...]
            ep[k] = jax.lax.slice_in_dim(jnp.concatenate([p[k] for p in parts], axis=axis), 0, N, axis=axis)
        return ep

    def _achievable(self, params, cand, placeholders):
        """Host search of the first `num_goals` successful candidates of every seed, in
        rounds of `num_goals` as `reference.achievable_goals` (whose numbers it gives)."""
        S, total = cand.shape[:2]
        n, B = self.num_goals, self.batch
        found = [[] for _ in range(S)]
        goal_buf = np.zeros((S, n, self.env.goal_dim), np.float32)
        key_buf = np.array(jax.device_get(jax.random.key_data(placeholders)) if _typed(placeholders)
                           else jax.device_get(placeholders))
        cand_host = np.array(jax.device_get(jax.random.key_data(cand)) if _typed(cand) else jax.device_get(cand))
        tries = np.full(S, total, np.int64)
        for lo in range(0, total, B):
            ep = self._episodes(params, cand[:, lo:lo + B])
            succ, goals = jax.device_get((ep["success"], ep["goal"]))
            for s in range(S):
                for j in np.flatnonzero(succ[s]):
                    if len(found[s]) < n:
                        found[s].append(lo + j)
                        goal_buf[s, len(found[s]) - 1] = goals[s, j]
                        key_buf[s, len(found[s]) - 1] = cand_host[s, lo + j]
                        if len(found[s]) == n:
                            tries[s] = (((lo + j) // n) + 1) * n
            if all(len(f) == n for f in found):
                break
        count = np.array([len(f) for f in found], np.int32)
        keys = jax.random.wrap_key_data(key_buf) if _typed(placeholders) else jnp.asarray(key_buf)
        return jnp.asarray(goal_buf), keys, count, tries

    def __call__(self, params, keys):
        self._calls = 0
        t0 = time.perf_counter()
        ep_keys, cand, placeholders = self._keys_program()(keys)
        out = dict(self._program("episode_summary", metrics.episode_summary)(self._episodes(params, ep_keys)))
        self.timings = {"episodes_s": time.perf_counter() - t0}
        if self.num_goals == 0:
            return out, None
        t0 = time.perf_counter()
        goals, reset_keys, count, tries = self._achievable(params, cand, placeholders)
        out["achievable_tries"] = jnp.asarray(tries, jnp.float32)
        self.timings["achievable_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        grids = self._continuity(params, goals, reset_keys, count, out)
        self.timings["continuity_s"] = time.perf_counter() - t0
        out = {k: jnp.asarray(v, jnp.float32) for k, v in out.items()}
        return out, grids

    def _continuity(self, params, goals, reset_keys, count, out) -> dict:
        """The adjacent grids of every multiplier around the achievable goals; their
        scalars go into `out` (suffixed per multiplier where there are several)."""
        S, n = goals.shape[:2]
        run = max(int(count.max()), 1)  # goals past every seed's count are not run (weight 0)
        base = self._episodes(params, reset_keys[:, :run], goals[:, :run])
        mask = jnp.arange(n)[None, :] < jnp.asarray(count)[:, None]
        valid = mask & _pad(base["success"], n, False)
        obs, alive = _pad(base["obs"], n, 0.0, axis=2), _pad(base["alive"], n, False, axis=2)
        chunks = self._kl_chunks(n)
        grids = {}
        for m in self.multipliers:
            grid = self._program("grid", self._grid_one, m)(goals)  # [S, n, C, G]
            C = grid.shape[2]
            pert = self._episodes(params, jnp.repeat(reset_keys[:, :run], C, axis=1),
                                  grid[:, :run].reshape(S, run * C, -1))
            kl = self._program("kl", self._kl_one, chunks)(params, obs, alive, goals, grid)
            gap = _pad(pert["return"].reshape(S, run, C) - base["return"][:, :, None], n, 0.0)
            succ = _pad(pert["success"].reshape(S, run, C).astype(jnp.float32), n, 0.0)
            cm = self._program("summary", self._summary_one, m)(kl, gap, succ, valid)
            if self.worst_steps:
                cm.update(self._worst(m, params, (obs, alive), goals, reset_keys, base, valid, run))
            grids[m] = cm
            sfx = "" if len(self.multipliers) == 1 else f"_x{m:g}"
            for k in ("num_achievable", "kl_adjacent", "return_gap", "adjacent_success_rate", *WORST):
                if k in cm:
                    out[k + sfx] = cm[k]
        return grids

    def _worst(self, m, params, states: tuple, goals, reset_keys, base, valid, run) -> dict:
        """The worst-case neighbours of every achievable goal (`states`: the (obs, alive) of each
        goal's trajectory) and one episode at each from the
        goal's own reset: g + ε* by gradient on the KL, and with the return attack on g + ε_J
        by gradient of the return from ε*. The worse of the two counts for the return gap and
        success: a goal's worst neighbour succeeds only if both do. Both are scored by episodes
        of the env itself."""
        t0 = time.perf_counter()
        eps, kl = self._program("worst", self._worst_one, m)(params, *states, goals)
        n, keys = goals.shape[1], reset_keys[:, :run]
        at = self._episodes(params, keys, (goals + eps)[:, :run])
        gap, succ = at["return"] - base["return"], at["success"]
        out = {}
        if self.gradient_env is not None:
            eps_j = self._program("attack", self._attack_one, m)(params, keys, goals[:, :run], eps[:, :run])
            at_j = self._episodes(params, keys, goals[:, :run] + eps_j)
            gap, succ = jnp.minimum(gap, at_j["return"] - base["return"]), succ & at_j["success"]
            out["attack_epsilon"] = _pad(eps_j, n, 0.0)
        gap, succ = _pad(gap, n, 0.0), _pad(succ.astype(jnp.float32), n, 0.0)
        worst = dict(self._program("worst_summary", metrics.worst_summary)(kl, gap, succ, valid))
        self.timings["worst_case_s"] = self.timings.get("worst_case_s", 0.0) + time.perf_counter() - t0
        return {**worst, **out, "worst_epsilon": eps, "worst_kl": kl}

    # -- ahead-of-time compilation

    def _planned(self, params) -> list:
        """[(program, its arguments' shapes)] of every program a call runs, for seed-stacked `params`
        (arrays or shapes), in the order it runs them; the return attack's programs are left to
        the call (its batch is the number of goals some seed found)."""
        params = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), params)
        S, B, G, n = jax.tree.leaves(params)[0].shape[0], self.batch, self.env.goal_dim, self.num_goals
        keys = jax.eval_shape(lambda: jax.random.split(jax.random.PRNGKey(0), S))  # as the run loop makes them
        batch_keys = jax.eval_shape(lambda k: jax.vmap(lambda x: jax.random.split(x, B))(k), keys)
        rollout_args = (params, batch_keys, _shape((S, B, G), jnp.float32), _shape((S, B), bool))
        keys_program = self._keys_program()
        ep = jax.eval_shape(self._rollout.jitted, *rollout_args)
        plan = [(self._rollout, rollout_args), (keys_program, (keys,)),
                (self._program("episode_summary", metrics.episode_summary), (_episodes_of(ep, self.num_episodes),))]
        if n == 0:
            return plan
        base = _episodes_of(ep, n)
        obs, alive, goals = base["obs"], base["alive"], _shape((S, n, G), jnp.float32)
        chunks = self._kl_chunks(n)
        for m in self.multipliers:
            grid_program = self._program("grid", self._grid_one, m)
            grid = jax.eval_shape(grid_program.jitted, goals)
            kl_program = self._program("kl", self._kl_one, chunks)
            kl = jax.eval_shape(kl_program.jitted, params, obs, alive, goals, grid)
            cells, valid = _shape(kl.shape, jnp.float32), _shape((S, n), bool)
            plan += [(grid_program, (goals,)), (kl_program, (params, obs, alive, goals, grid)),
                     (self._program("summary", self._summary_one, m), (kl, cells, cells, valid))]
            if self.worst_steps:
                worst_program = self._program("worst", self._worst_one, m)
                _, worst_kl = jax.eval_shape(worst_program.jitted, params, obs, alive, goals)
                per_goal = _shape((S, n), jnp.float32)
                plan += [(worst_program, (params, obs, alive, goals)),
                         (self._program("worst_summary", metrics.worst_summary), (worst_kl, per_goal, per_goal, valid))]
        return plan

    def compile(self, params, workers: int | None = None) -> None:
        """Compile every program of a call for `params`' shapes (`_planned`); later calls only
        execute them. XLA compiles up to `workers` programs at once (default: one per host core)
        while this thread lowers the next: lowering holds the GIL, XLA's compilation lets it go."""
        todo, seen = [], set()
        for program, args in self._planned(params):
            signature = _signature(args)
            compiled = self._compiled.get(program.key, (None,))[0] == signature
            if not compiled and (program.key, signature) not in seen:  # one run per multiplier compiles once
                seen.add((program.key, signature))
                todo.append((program, args, signature))
        errors, done = [], []
        with ThreadPoolExecutor(max(1, min(len(todo), workers or os.cpu_count() or 1)),
                                thread_name_prefix="evaluator-xla") as pool:
            for program, args, signature in todo:
                try:  # one program that fails leaves the others to compile
                    t0 = time.perf_counter()
                    lowered = program.jitted.lower(*args)
                    self.compile_seconds[program.key] = {"lower_s": time.perf_counter() - t0}
                    done.append(pool.submit(self._compile_lowered, program.key, signature, lowered))
                except Exception as e:  # noqa: BLE001 - raised below
                    errors.append(e)
        errors += [f.exception() for f in done if f.exception() is not None]
        if errors:
            raise errors[0]

    def _compile_lowered(self, key, signature, lowered) -> None:
        t0 = time.perf_counter()
        self._compiled[key] = (signature, lowered.compile(COMPILER_OPTIONS))
        self.compile_seconds[key]["compile_s"] = time.perf_counter() - t0

    def compile_in_background(self, params, workers: int | None = None) -> threading.Thread:
        """`compile` in a daemon thread (XLA compiles on the host while the accelerator
        trains); a program that fails to compile there compiles at its first call instead."""
        # The shapes now (the arrays may be donated to the next chunk); the plan's traces in the thread.
        params = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), params)

        def work():
            try:
                self.compile(params, workers)
            except Exception:  # noqa: BLE001 - the foreground call compiles what is missing
                pass

        self._thread = threading.Thread(target=work, name="evaluator-compile", daemon=True)
        self._thread.start()
        return self._thread

    def wait(self) -> None:
        """Until a background compilation is done (a process must not exit inside one)."""
        if self._thread is not None:
            self._thread.join()


WORST = ("kl_worst", "return_gap_worst", "worst_adjacent_success_rate")
TRAJECTORY = ("obs", "alive")  # a rollout's per-step outputs, [S, T, B, ...]; the rest are [S, B, ...]


def _typed(keys) -> bool:
    return jnp.issubdtype(keys.dtype, jax.dtypes.prng_key)


def _shape(shape, dtype) -> jax.ShapeDtypeStruct:
    return jax.ShapeDtypeStruct(tuple(shape), dtype)


def _signature(args) -> tuple:
    """What an executable compiled ahead of time needs its arguments to match: their tree and
    each leaf's shape and dtype."""
    leaves, tree = jax.tree.flatten(args)
    return tree, tuple((tuple(x.shape), jnp.dtype(x.dtype)) for x in leaves)


def _episodes_of(ep: dict, n: int) -> dict:
    """The shapes `_episodes` gives for `n` episodes, from a rollout's `ep` (`[S, T, B, ...]` for
    obs and alive, `[S, B, ...]` for the rest)."""
    return {k: _shape(v.shape[:2] + (n,) + v.shape[3:] if k in TRAJECTORY else v.shape[:1] + (n,) + v.shape[2:],
                      v.dtype) for k, v in ep.items()}


def _pad(x, n: int, value, axis: int = 1):
    """`x` padded with `value` to length `n` along `axis`."""
    missing = n - x.shape[axis]
    if missing <= 0:
        return x
    shape = list(x.shape)
    shape[axis] = missing
    return jnp.concatenate([x, jnp.full(shape, value, x.dtype)], axis=axis)


__all__ = ["DEFAULT_BATCH", "Evaluator"]
