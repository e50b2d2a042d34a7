"""A run dir: created (or refused) before anything compiles, locked for the life of the
run, and its CSV logs appended so that a resumed run keeps the rows it checkpointed."""

from __future__ import annotations

import csv
import errno
import os
import shutil
from pathlib import Path

RUN_FILES = ("config.json", "metrics.csv", "timing.csv", "summary.json", "params.msgpack")
# What shows a run has trained there (a config.json alone is a run that never started).
TRAINED = ("metrics.csv", "summary.json", "params.msgpack", "checkpoints")
LOCK = ".lock"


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


def prepare_run_dir(run_dir: str | os.PathLike, overwrite: bool = False) -> Path:
    """Empty the locked `run_dir` of an earlier run's files; refuse one that holds a trained
    run unless `overwrite` (`RunDirLock` first, which also refuses a file in the way:
    `overwrite` must never delete a live run's files)."""
    path = Path(run_dir)
    try:
        held = path.is_dir() and any((path / f).exists() for f in TRAINED)
        if held and not overwrite:
            raise RunDirError(f"run dir {path} already holds a run; pass --overwrite, --resume it or pick another "
                              "--run-dir")
        for f in RUN_FILES:
            (path / f).unlink(missing_ok=True)
        shutil.rmtree(path / "checkpoints", ignore_errors=True)
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise _fs_error(path, err) from None
    return path


def open_run_dir(run_dir: str | os.PathLike, overwrite: bool = False, resume: bool = False) -> RunDirLock:
    """Lock `run_dir` and, unless resuming, prepare it (before anything compiles); the lock
    is the caller's to release."""
    lock = RunDirLock(run_dir)
    try:
        if not resume:
            prepare_run_dir(run_dir, overwrite)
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
