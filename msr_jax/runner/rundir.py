"""A run dir: created (or refused) before anything compiles, locked for the life of the
run, and its CSV logs appended so that a resumed run keeps the rows it checkpointed.

Only a dir msr-jax made is ever reused or cleared: one it created or took is marked with
`MARK`, and an existing dir is taken only when it is empty, marked, or a run written
before the mark (nothing in it but the files a run writes, its config.json ours).
"""

from __future__ import annotations

import csv
import errno
import fnmatch
import json
import os
import shutil
from pathlib import Path

RUN_FILES = ("config.json", "metrics.csv", "timing.csv", "summary.json", "params.msgpack")
LOCK = ".lock"
MARK = ".msr-jax-run"
# Every name a run writes into its dir (TensorBoard's and W&B's logs, the plots, checkpoints).
WRITTEN = (*RUN_FILES, LOCK, MARK, "checkpoints", "curves.png", "heatmap*.png", "events.out.tfevents.*", "wandb",
           "*.tmp")

class RunDirError(ValueError):
    pass


def _fs_error(path: Path, err: OSError) -> RunDirError:
    reason = {errno.EROFS: "read-only file system", errno.ENOSPC: "no space left", errno.ENAMETOOLONG:
              "file name too long", errno.ENOTDIR: "a path component is a file", errno.EACCES: "permission denied"}
    return RunDirError(f"run dir {path}: {reason.get(err.errno, err.strerror or type(err).__name__)}")


class RunDirLock:
    """An exclusive OS lock on `run_dir/.lock` (released by the kernel when the process dies),
    with the holder's PID in the file so a refusal can name it."""

    def __init__(self, run_dir: str | os.PathLike):
        import fcntl

        self.path = Path(run_dir)
        try:
            if self.path.exists() and not self.path.is_dir():
                raise RunDirError(f"run dir {self.path}: a file is there, not a directory")
            self.path.mkdir(parents=True, exist_ok=True)
            self.fd = os.open(self.path / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise _fs_error(self.path, err) from None
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(self.fd, 32, 0).decode(errors="replace").strip() or "another process"
            os.close(self.fd)
            raise RunDirError(f"run dir {self.path} is in use by process {holder}; wait for it or pick another "
                              "--run-dir") from None
        os.ftruncate(self.fd, 0)
        os.pwrite(self.fd, str(os.getpid()).encode(), 0)

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)  # closing the descriptor drops the lock
            self.fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()


def _names(path: Path) -> list[str]:
    return sorted(n for n in os.listdir(path) if n != LOCK)


def _ours_from_before_the_mark(path: Path, names: list[str]) -> bool:
    """A run dir written before runs were marked: only names a run writes, and a config.json of ours."""
    if not all(any(fnmatch.fnmatch(n, w) for w in WRITTEN) for n in names):
        return False
    try:
        config = json.loads((path / "config.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(config, dict) and ({"version", "experiment"} <= config.keys()
                                         or {"args", "algo_config"} <= config.keys())


def claim(run_dir: str | os.PathLike) -> None:
    """Refuse, touching nothing, a dir that msr-jax may not write a fresh run into: one that
    holds anything but a run of ours (a user's own files must never be replaced)."""
    path = Path(run_dir)
    try:
        if not path.is_dir() or (path / MARK).is_file():
            return  # nothing there yet (or a file in the way, which the lock names), or ours
        names = _names(path)
        if names and not _ours_from_before_the_mark(path, names):
            shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
            raise RunDirError(f"run dir {path}: not a run dir of msr-jax (it holds {shown}); pick an empty or new "
                              "--run-dir")
    except OSError as err:
        raise _fs_error(path, err) from None


def trained(run_dir: str | os.PathLike) -> bool:
    """Whether the run there has anything that a fresh run would lose: results, a checkpoint
    or a metrics row (a config.json alone is a run that stopped before its first chunk)."""
    path = Path(run_dir)
    if (path / "summary.json").exists() or (path / "params.msgpack").exists():
        return True
    ckpts = path / "checkpoints"
    if ckpts.is_dir() and any(n.isdigit() for n in os.listdir(ckpts)):
        return True
    try:
        with open(path / "metrics.csv", "rb") as f:
            return len(f.read(1 << 16).splitlines()) > 1
    except OSError:
        return False


def mark(run_dir: str | os.PathLike) -> None:
    """Mark `run_dir` as a run dir of msr-jax (what lets a later run reuse or clear it)."""
    (Path(run_dir) / MARK).write_text("a run dir of msr-jax: --overwrite replaces everything in it\n")


def _clear(path: Path) -> None:
    """Everything in a marked run dir but its lock (a link is removed, never followed)."""
    for name in _names(path):
        entry = path / name
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()


def prepare_run_dir(run_dir: str | os.PathLike, overwrite: bool = False) -> Path:
    """Empty the locked `run_dir` of an earlier run and mark it; refuse a dir that is not a
    run dir of ours, and one that holds a trained run unless `overwrite` (`RunDirLock`
    first, which also refuses a file in the way: `overwrite` must never delete a live run's files)."""
    path = Path(run_dir)
    claim(path)
    try:
        if trained(path) and not overwrite:
            raise RunDirError(f"run dir {path} already holds a run; pass --overwrite, --resume it or pick another "
                              "--run-dir")
        path.mkdir(parents=True, exist_ok=True)
        _clear(path)
        mark(path)
    except OSError as err:
        raise _fs_error(path, err) from None
    return path


def open_run_dir(run_dir: str | os.PathLike, overwrite: bool = False, resume: bool = False) -> RunDirLock:
    """Lock `run_dir` and, unless resuming, prepare it (before anything compiles); the lock
    is the caller's to release. A fresh run's dir is claimed before the lock file is made."""
    if not resume:
        claim(run_dir)
    lock = RunDirLock(run_dir)
    try:
        if not resume:
            prepare_run_dir(run_dir, overwrite)
        elif not (Path(run_dir) / MARK).exists():
            mark(run_dir)  # a run from before the mark: --resume has read its config
    except OSError as err:
        lock.release()
        raise _fs_error(Path(run_dir), err) from None
    except BaseException:
        lock.release()
        raise
    return lock


class CsvLog:
    """Appends rows; on resume keeps only the rows of chunks already checkpointed (and
    drops rows it cannot read, saying how many)."""

    def __init__(self, path: Path, keep_chunks: int, log=print):
        self.path = path
        rows, bad = [], 0
        if keep_chunks and path.exists():
            with open(path, newline="", errors="replace") as f:
                for r in csv.DictReader(f):
                    try:
                        if int(r["chunk"]) < keep_chunks:
                            rows.append(r)
                    except (KeyError, TypeError, ValueError):
                        bad += 1
        if bad:
            log(f"{path}: {bad} unreadable row(s) left out")
        self.fieldnames = list(rows[0]) if rows else None
        self.file = open(path, "w", newline="")
        self.writer = None
        for r in rows:
            self.write(r)

    def write(self, row: dict) -> None:
        if self.writer is None:
            self.fieldnames = self.fieldnames or list(row)
            # A resumed run keeps its header: a column added since it started is left out.
            self.writer = csv.DictWriter(self.file, fieldnames=self.fieldnames, extrasaction="ignore")
            self.writer.writeheader()
        self.writer.writerow(row)
        self.file.flush()

    def close(self) -> None:
        self.file.close()
