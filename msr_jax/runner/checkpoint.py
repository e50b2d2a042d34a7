"""Whole-state checkpoints with orbax: params, target params, optimiser states,
replay buffer, env states, rng, counters and the traced hyper-parameters: the
entire `TrainState` pytree (stacked over seeds), so a resumed run continues
exactly where it stopped.

Orbax writes each step to a temporary directory and renames it when complete,
so a crash mid-write never leaves a half checkpoint that looks finished. Orbax
does not notice a checkpoint whose bytes changed afterwards (a flipped bit, a
bad disk), so each checkpoint also carries a content digest: the SHA-256 of
every file in `checkpoints/<chunk>/`, written to `<chunk>/sha256.json` after
the data is on disk. A checkpoint without that file was cut before its digest
(a crash) and is trusted only when it predates digests (see `_Format`) or when
no checkpoint verifies.
`restore` checks the digest and falls back to the newest checkpoint that
verifies; a bad one is moved to `checkpoints/set-aside/`, never deleted.
"""

from __future__ import annotations

import contextlib
import gc
import hashlib
import inspect
import json
import logging
import os
import re
import sys
from pathlib import Path

import jax
import orbax.checkpoint as ocp

from msr_jax.runner import best, distributed, signals
from msr_jax.runner.devices import on_one_device
from msr_jax.runner.rundir import refuse_shorter

# Orbax logs every save at INFO; the run loop reports what matters.
logging.getLogger("absl").setLevel(logging.WARNING)

DIGEST = "sha256.json"  # in each checkpoint dir, written last
FORMAT = "format.json"  # in checkpoints/: which chunks predate digests
NO_DIGEST = "no digest (cut before its digest was written)"
SET_ASIDE = "set-aside"  # in checkpoints/: skipped checkpoints, kept for inspection (orbax ignores the name)


class CheckpointError(RuntimeError):
    pass


def _orbax_leftover(report) -> bool:
    """An 'Exception ignored' report of what a failed orbax call leaves behind: its coroutines,
    closed unawaited, and its threads' calls into an event loop already closed."""
    closed = isinstance(report.exc_value, RuntimeError) and "Event loop is closed" in str(report.exc_value)
    return inspect.iscoroutine(report.object) or closed


def _without_leftovers(hook):
    def unraisable(report):
        if not _orbax_leftover(report):
            hook(report)

    unraisable.drops_orbax_leftovers = True
    return unraisable


@contextlib.contextmanager
def _quiet():
    """Orbax's log and the 'Exception ignored' reports of what a failed call leaves kept off
    stderr: what went wrong comes as our own one line. After a failure the reports stay
    filtered (orbax's threads may still report once the block is left)."""
    loggers = [logging.getLogger(name) for name in ("absl", "orbax")]
    levels = [logger.level for logger in loggers]
    hook = sys.unraisablehook
    for logger in loggers:
        logger.setLevel(logging.CRITICAL + 1)
    sys.unraisablehook = hook if getattr(hook, "drops_orbax_leftovers", False) else _without_leftovers(hook)
    failed = True
    try:
        yield
        failed = False
    finally:
        if failed:
            gc.collect()  # what the failure left unreferenced goes now, its reports dropped
        else:
            sys.unraisablehook = hook
        for logger, level in zip(loggers, levels):
            logger.setLevel(level)


def _mismatch_detail(err: Exception) -> str | None:
    """The state's shape or structure orbax found different, in words; None for any other error."""
    text = str(err)
    shapes = re.search(r"Requested shape: (\(.*?\)) is not compatible with the stored shape: (\(.*?\))", text)
    if shapes:
        return f"this config's state has an array of shape {shapes[1]} where the checkpoint holds {shapes[2]}"
    if "tree structure" in text.lower() or "do not match" in text.lower():
        return "this config's state has another structure than the checkpoint's"
    return None


def _file_digests(step_dir: Path, sync: bool = False) -> dict[str, str]:
    """{path relative to step_dir: sha256} of every file but the digest itself; `sync`
    flushes each file to disk first, so the digest is never durable before the data."""
    out = {}
    for f in sorted(p for p in step_dir.rglob("*") if p.is_file() and p.name != DIGEST):
        with open(f, "rb") as fh:
            if sync:
                os.fsync(fh.fileno())
            out[str(f.relative_to(step_dir))] = hashlib.file_digest(fh, "sha256").hexdigest()
    return out


def _write_json_atomic(path: Path, obj) -> None:
    """Write, flush, rename: a reader sees the whole file or none of it."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=1, sort_keys=True)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def _mismatch(expected: dict, actual: dict) -> str | None:
    """The first difference between two digest maps, in words; None if they agree."""
    for name in sorted(expected.keys() | actual.keys()):
        if name not in actual:
            return f"file {name} is missing"
        if name not in expected:
            return f"file {name} was not in the checkpoint when it was written"
        if expected[name] != actual[name]:
            return f"digest mismatch in {name}"
    return None


MISFIT = "does not fit this config"


def _unreadable(err: Exception, verified: bool) -> str:
    """Why a checkpoint did not restore: one that verifies and has another shape than the state
    is intact and written by another config (config.json changed since), not corrupt."""
    misfit = _mismatch_detail(err)
    if misfit is not None and verified:
        return f"{MISFIT}: {misfit} (its digest verifies: config.json was changed after the run wrote it)"
    detail = str(err).splitlines()[0][:160] if str(err) else "no detail"
    return f"could not be read ({type(err).__name__}: {detail}); it may be corrupt or from another config"


def _saved_leaf(raw, path, leaf):
    """The array at `path` (a jax key path) in orbax's raw restore, checked against `leaf`."""
    node = raw
    for key in path:
        name = getattr(key, "name", getattr(key, "key", getattr(key, "idx", None)))
        node = node[name] if isinstance(node, list) or name in node else node[str(name)]
    if node.shape != leaf.shape or node.dtype != leaf.dtype:
        raise ValueError(f"{jax.tree_util.keystr(path)}: saved {node.dtype}{list(node.shape)}, "
                         f"expected {leaf.dtype}{list(leaf.shape)}")
    sharding = getattr(leaf, "sharding", None)
    return jax.device_put(node, sharding) if sharding is not None else node


class _Format:
    """`checkpoints/format.json`: written before the first checkpoint with a digest.

    Checkpoints written before digests existed have no `sha256.json`. They are accepted
    unverified, but only if they predate digests: the directory has no format file (no
    digest-aware writer ever saved there), or the format file lists them in
    `predate_digests` (they were there when digests began). Any other checkpoint without
    a digest was cut between its data and its digest, and is never trusted.
    """

    def __init__(self, directory: Path):
        self.path = directory / FORMAT

    def predates_digests(self, chunk: int) -> bool:
        if not self.path.exists():
            return True
        try:
            return chunk in json.loads(self.path.read_text())["predate_digests"]
        except (OSError, ValueError, KeyError, TypeError):
            return False  # an unreadable format file trusts nothing undigested

    def ensure(self, undigested: list[int]) -> None:
        if not self.path.exists():
            _write_json_atomic(self.path, {"version": 1, "digest": "sha256 per file",
                                           "predate_digests": sorted(undigested)})


class Checkpointer:
    """Saves `(state, chunk)` under `run_dir/checkpoints/<chunk>`; keeps the last `keep`.

    After `restore`, `skipped` holds one line per checkpoint it passed over (newest first).
    """

    def __init__(self, run_dir: str | Path, keep: int = 3):
        if keep < 1:
            raise ValueError(f"checkpoint keep: must be >= 1, got {keep}")
        self.directory = Path(run_dir).resolve() / "checkpoints"
        with _quiet():
            self.manager = ocp.CheckpointManager(
                self.directory,
                options=ocp.CheckpointManagerOptions(max_to_keep=keep, enable_async_checkpointing=False),
            )
        self.format = _Format(self.directory)
        self.skipped: list[str] = []

    def save(self, chunk: int, state) -> None:
        """`chunk`: the number of chunks completed when `state` was reached."""
        # With several processes every one saves its shards; process 0 alone keeps the books.
        main = distributed.is_main()
        # Checkpoints at or past `chunk` belong to a timeline abandoned by a fallback; orbax
        # would refuse the save (or keep the stale one as "latest"), so set them aside.
        stale = [s for s in self.manager.all_steps() if s >= chunk]
        if main:
            self.directory.mkdir(parents=True, exist_ok=True)
            self.format.ensure([s for s in self.manager.all_steps() if not (self._step_dir(s) / DIGEST).exists()])
            for s in stale:
                self._set_aside(s)
        distributed.barrier(f"checkpoint {chunk}: set aside")
        with _quiet():
            if stale:
                self.manager.reload()
            self.manager.save(chunk, args=ocp.args.StandardSave(state), force=True)
            self.manager.wait_until_finished()
        if main:
            step_dir = self._step_dir(chunk)
            _write_json_atomic(step_dir / DIGEST, _file_digests(step_dir, sync=True))
        distributed.barrier(f"checkpoint {chunk}: digest")

    def latest(self) -> int | None:
        """The newest checkpoint, verified or not (see `latest_verified`)."""
        return self.manager.latest_step()

    def latest_verified(self) -> int | None:
        """The newest chunk whose checkpoint verifies (or predates digests); None if none."""
        return next((s for s in self._steps_newest_first() if self.verify(s) is None), None)

    def verify(self, chunk: int) -> str | None:
        """None if checkpoint `chunk` matches its digest (or predates digests); else why not."""
        step_dir = self._step_dir(chunk)
        try:
            expected = json.loads((step_dir / DIGEST).read_text())
        except FileNotFoundError:
            if self.format.predates_digests(chunk):
                return None  # written before digests existed: accepted unverified
            return NO_DIGEST
        except (OSError, ValueError) as err:
            return f"digest file unreadable ({type(err).__name__})"
        if not isinstance(expected, dict):
            return "digest file unreadable (not a mapping)"
        try:
            return _mismatch(expected, _file_digests(step_dir))
        except OSError as err:
            return f"could not be read ({type(err).__name__}: {err.strerror or err})"

    def restore(self, like, chunk: int | None = None):
        """Restore into the structure (and shapes, dtypes) of `like`: `(state, chunk)`.

        With `chunk` None: the newest checkpoint that verifies and reads; the ones passed
        over are described in `self.skipped` and moved to `checkpoints/set-aside/`.
        """
        self.skipped = []
        if chunk is not None:
            return self._restore_one(like, chunk), chunk
        steps = self._steps_newest_first()
        if not steps:
            raise CheckpointError(f"no checkpoint in {self.directory}")
        reasons = {}
        for step in steps:
            try:
                state = self._restore_one(like, step)
            except CheckpointError as err:
                reasons[step] = err.reason
                continue
            self._skip(reasons)
            return state, step
        # Nothing verifies: a run killed between its first checkpoint's data and its digest
        # still has that checkpoint, complete as far as orbax knows; better than starting over.
        for step in (s for s in steps if reasons[s] == NO_DIGEST):
            try:
                state = self._restore_one(like, step, unverified=True)
            except CheckpointError:
                continue
            self._skip({s: r for s, r in reasons.items() if s != step})
            self.skipped.append(f"chunk {step}: restored without a digest (cut before its digest was written)")
            return state, step
        newest = steps[0]
        if reasons[newest].startswith(MISFIT):
            raise CheckpointError(f"checkpoint {self._step_dir(newest)}: {reasons[newest]}")
        raise CheckpointError(f"checkpoints in {self.directory} could not be read: none of {len(steps)} verifies "
                              f"and restores (the newest, chunk {newest}: {reasons[newest]})")

    def close(self) -> None:
        with _quiet():
            self.manager.close()

    # ------------------------------------------------------------------ internals

    def _step_dir(self, chunk: int) -> Path:
        return self.directory / str(chunk)

    def _steps_newest_first(self) -> list[int]:
        return sorted(self.manager.all_steps(), reverse=True)

    def _restore_one(self, like, chunk: int, unverified: bool = False):
        """Checkpoint `chunk` if it verifies (or `unverified`) and reads; CheckpointError (with
        `.reason`) if not."""
        reason = self.verify(chunk) if self._step_dir(chunk).is_dir() else "no such checkpoint"
        if reason is None or (unverified and reason == NO_DIGEST):
            with _quiet():
                try:
                    if not (self._step_dir(chunk) / DIGEST).exists() and not unverified:  # predates digests
                        return self._restore_by_name(like, chunk)
                    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
                    return self.manager.restore(chunk, args=ocp.args.StandardRestore(abstract))
                except Exception as err:  # orbax raises many kinds; the user needs one message
                    reason = _unreadable(err, verified=not unverified)
        error = CheckpointError(f"checkpoint {self._step_dir(chunk)}: {reason}")
        error.reason = reason
        raise error

    def _restore_by_name(self, like, chunk: int):
        """A checkpoint from before digests, leaf by leaf into `like`. Its code's state had no
        empty fields (such as `Transition.info = None`, added since), which orbax's structure
        check would refuse; every array of `like` must still be there, with its shape and dtype."""
        raw = self.manager.restore(chunk, args=ocp.args.StandardRestore())
        n_saved = len(jax.tree.leaves(raw))
        if n_saved != len(jax.tree.leaves(like)):
            raise ValueError(f"{n_saved} arrays saved, the state has {len(jax.tree.leaves(like))}")
        return jax.tree_util.tree_map_with_path(lambda path, leaf: _saved_leaf(raw, path, leaf), like)

    def _skip(self, reasons: dict[int, str]) -> None:
        """Record and set aside the checkpoints a fallback passed over (newest first)."""
        main = distributed.is_main()
        for step, reason in reasons.items():
            where = self._set_aside(step) if main else None
            kept = f"moved to {where}" if where else "left in place"
            self.skipped.append(f"checkpoint {self._step_dir(step)} skipped: {reason}; {kept}, not deleted")
        if reasons:
            distributed.barrier("checkpoints set aside")
            self.manager.reload()

    def _set_aside(self, chunk: int) -> Path | None:
        """Move checkpoint `chunk` under checkpoints/set-aside/ (a fresh name); None if it cannot move."""
        aside = self.directory / SET_ASIDE
        target, n = aside / str(chunk), 1
        while target.exists():
            target, n = aside / f"{chunk}.{n}", n + 1
        try:
            aside.mkdir(exist_ok=True)
            os.rename(self._step_dir(chunk), target)
        except OSError:
            return None  # e.g. a read-only run dir: restoring still works, saving will say why not
        return target


def initial_state(agent, env, cfg, path: Path, state, resume: bool, log):
    """(the state to start from, its chunk, the checkpointer): `state`, or the latest checkpoint
    in `path` where `resume` asks for it."""
    with signals.deferred():  # orbax's calls are never cut in the middle
        ckpt = Checkpointer(path, cfg.keep_checkpoints)
    signals.check()
    if not resume:
        return state, 0, ckpt
    if ckpt.latest() is None:  # stopped before its first checkpoint was complete: nothing to continue from
        log(f"no checkpoint in {ckpt.directory} yet (the run stopped before its first was complete): training "
            "from the start")
        return state, 0, ckpt
    signals.phase("restoring")
    with signals.deferred():
        state, start = ckpt.restore(state)
    signals.check()
    for skipped in ckpt.skipped:
        log(skipped)
    refuse_shorter(path, agent, start)
    log(f"resumed {path} at chunk {start}/{agent.num_chunks}"
        + ("; episodes restart (host simulator state is not checkpointed)" if env.host_pool else ""))
    return state, start, ckpt


def restore_best(agent, cfg, run_dir: Path, state, start: int, resume: bool, log) -> best.Best:
    """The best policies kept so far (--final-policy best): none for a new run; a resumed run's
    from `best.FILE` in its run dir."""
    kept, file = best.empty(cfg.num_seeds), run_dir / best.FILE
    if not resume or not file.exists():
        return kept
    then = ("chosen from the periodic evaluations to come" if start < agent.num_chunks else
            "none is recorded, so the final evaluation scores the last policy")
    try:
        kept, dropped = best.from_bytes(file.read_bytes(), on_one_device(agent.params_of(state)), start)
    except (OSError, ValueError, KeyError) as err:
        log(f"{file.name} could not be read ({err}): the best policy is {then}")
        return kept
    if dropped:
        log(f"seed(s) {dropped}: their best policy came after chunk {start}, which is trained again; "
            "chosen anew from the evaluations to come")
    return kept
