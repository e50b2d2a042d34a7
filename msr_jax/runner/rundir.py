"""A run dir: created (or refused) before anything compiles, locked for the life of the
run, and its CSV logs appended so that a resumed run keeps the rows it checkpointed.

Only a dir msr-jax made is ever reused or cleared: one it created or took is marked with
`MARK`, and an existing dir is taken only when it is empty, marked, or a run written
before the mark (nothing in it but the files a run writes, its config.json ours).
Files are written whole (`write_atomic`), a failure to write is one line (`guarded`), and
what a resume reads before it compiles (the newest checkpoint, the last chunk's metrics,
the summary before) is read here, without orbax.
"""

from __future__ import annotations

import csv
import errno
import fnmatch
import json
import os
import re
import shutil
from pathlib import Path

import numpy as np

from msr_jax.runner.jsonable import to_jsonable

RUN_FILES = ("config.json", "metrics.csv", "timing.csv", "summary.json", "params.msgpack")
LOCK = ".lock"
MARK = ".msr-jax-run"
# Every name a run writes into its dir (TensorBoard's and W&B's logs, the plots, checkpoints).
WRITTEN = (*RUN_FILES, LOCK, MARK, "checkpoints", "curves.png", "heatmap*.png", "events.out.tfevents.*", "wandb",
           "*.tmp")

# Beside the checkpoints: the last checkpointed chunk's metrics per seed (summary.json's
# final_chunk_per_seed, the MSR KL of the last line, for a resume that trains no chunk).
LAST_CHUNK = "last_chunk.json"


class RunIOError(OSError):
    """Writing the run's files failed (a full disk, a read-only mount): one line, the path in it."""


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


def _check_files(path: Path) -> None:
    """Refuse a resume whose run files are not files (before anything compiles)."""
    for name in RUN_FILES:
        if (path / name).exists() and not (path / name).is_file():
            raise RunDirError(f"{path / name}: not a file; move it away to resume")


def open_run_dir(run_dir: str | os.PathLike, overwrite: bool = False, resume: bool = False) -> RunDirLock:
    """Lock `run_dir` and, unless resuming, prepare it (before anything compiles); the lock
    is the caller's to release. A fresh run's dir is claimed before the lock file is made."""
    if not resume:
        claim(run_dir)
    lock = RunDirLock(run_dir)
    try:
        if not resume:
            prepare_run_dir(run_dir, overwrite)
        else:
            _check_files(Path(run_dir))
            if not (Path(run_dir) / MARK).exists():
                mark(run_dir)  # a run from before the mark: --resume has read its config
    except OSError as err:
        lock.release()
        raise _fs_error(Path(run_dir), err) from None
    except BaseException:
        lock.release()
        raise
    return lock


class CsvLog:
    """Appends rows; on resume keeps only the rows of chunks already checkpointed (and drops
    rows it cannot read, saying how many). A row with a column the file lacks (`--eval-every`
    given on resume) rewrites the file with the column added, earlier rows empty there.
    Every rewrite goes through a temporary file, so a kill leaves the old file or the new."""

    def __init__(self, path: Path, keep_chunks: int, log=print):
        self.path = path
        if path.exists() and not path.is_file():
            raise RunDirError(f"{path}: not a file; move it away to resume")
        self.fieldnames, self.rows = _readable_rows(path, keep_chunks, log) if keep_chunks else (None, [])
        self.file = None
        self._rewrite()

    def write(self, row: dict) -> None:
        self.rows.append(row)
        new = [k for k in row if k not in (self.fieldnames or ())]
        if new:
            self.fieldnames = [*(self.fieldnames or ()), *new]
            self._rewrite()
        else:
            csv.DictWriter(self.file, fieldnames=self.fieldnames, extrasaction="ignore").writerow(row)
            self.file.flush()

    def _rewrite(self) -> None:
        if self.file is not None:
            self.file.close()
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w", newline="") as f:
            if self.fieldnames:
                writer = csv.DictWriter(f, fieldnames=self.fieldnames, restval="", extrasaction="ignore")
                writer.writeheader()
                writer.writerows(self.rows)
        os.replace(tmp, self.path)
        self.file = open(self.path, "a", newline="")

    def close(self) -> None:
        self.file.close()


def _number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return text == ""  # a column added after the row was written
    return True


def _readable_rows(path: Path, keep_chunks: int, log) -> tuple[list[str] | None, list[dict]]:
    """(the header, the rows of chunks below `keep_chunks`): each row read alone, so one bad
    line (cut, garbled, a field too large for csv) costs only itself; a row is kept when it has
    every column, numbers only, and a chunk not seen before."""
    try:
        lines = path.read_bytes().decode("utf-8", errors="replace").splitlines()
    except FileNotFoundError:
        return None, []
    header, rows, seen, bad = _fields(lines[0]) if lines else None, [], set(), 0
    if header is None or "chunk" not in header:
        bad, lines = len(lines) - 1 if lines else 0, []
    for line in lines[1:]:
        fields = _fields(line)
        if fields is None or len(fields) != len(header) or not all(map(_number, fields)):
            bad += 1
            continue
        row = dict(zip(header, fields))
        chunk = float(row["chunk"])
        if not (chunk.is_integer() and 0 <= chunk) or chunk in seen:
            bad += 1
        elif chunk < keep_chunks:
            seen.add(chunk)
            rows.append(row)
    if bad:
        log(f"{path}: {bad} unreadable row(s) left out")
    return (header if header is not None and "chunk" in header else None), rows


def _fields(line: str) -> list[str] | None:
    try:
        return next(csv.reader([line]), None)
    except csv.Error:  # e.g. a field past csv's size limit
        return None


def guarded(fn, *args, what: str | None = None):
    """`fn(*args)`, a failure to write turned into one line (RunIOError) with the path."""
    try:
        return fn(*args)
    except OSError as err:
        raise RunIOError(f"{what or err.filename or 'a run file'}: {err.strerror or err}") from None
    except Exception as err:  # orbax wraps the OSError of a full or read-only disk in its own errors
        cause = err
        while cause is not None and not isinstance(cause, OSError):
            cause = cause.__cause__ or cause.__context__
        code = re.search(r"os_error_code='(\d+)'", str(err))  # tensorstore's report of the OSError
        if cause is None and code is None and "No space left" not in str(err) and "Read-only" not in str(err):
            raise
        reason = (cause.strerror if cause is not None and cause.strerror else
                  os.strerror(int(code[1])) if code else str(err).splitlines()[0][:200])
        raise RunIOError(f"{what or 'a run file'} could not be written: {reason}") from None


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write `path` through a temporary file renamed over it: a full disk leaves the file as it
    was (or absent), never cut short or empty, and the error names it."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise RunIOError(f"{path} could not be written: {err.strerror or err}") from None


def newest_checkpoint(path: Path) -> int | None:
    """The newest complete (digest written) checkpoint's chunk in `path`, from its listing."""
    try:
        done = [int(p.name) for p in (path / "checkpoints").iterdir()
                if p.name.isdigit() and (p / "sha256.json").exists()]
    except OSError:
        return None
    return max(done, default=None)


def refuse_shorter(path: Path, agent, trained: int | None) -> None:
    """RunDirError if the run in `path` has trained more than `agent`'s chunks (`trained` of
    them): a resume cannot train backwards. The command line checks the newest checkpoint
    before compiling; the loop, the one it restored."""
    if trained is not None and trained > agent.num_chunks:
        raise RunDirError(f"--total-steps: the run in {path} has trained {trained * agent.steps_per_chunk:,} steps "
                          f"per seed already, more than the {agent.num_chunks * agent.steps_per_chunk:,} asked")


def left_behind(path: Path, phase: str, again: str | None = None) -> str:
    """What an interruption in `phase` leaves in the run dir, and the command that goes on from it
    (`again`, default `python train.py --resume <path>`)."""
    resume = again or f"python train.py --resume {path}"
    if phase == "evaluating":
        return f"interrupted during the final evaluation; the trained state is saved: {resume} evaluates it"
    if phase == "writing results":
        return f"interrupted while writing the results; the trained state is saved: {resume} evaluates it again"
    if phase == "restoring":
        return f"stopped while restoring the checkpoint; {path} is as it was: {resume} continues"
    latest = newest_checkpoint(path)
    if latest is None:
        return (f"stopped while {phase}, before the first checkpoint: nothing trained is kept; the same command "
                f"starts over in {path} (or remove it)")
    return f"stopped while {phase}; the checkpoint of chunk {latest} is kept: {resume} continues"


def write_last_chunk(path: Path, chunk: int, metrics: dict, msr_active_max) -> None:
    """`path`/LAST_CHUNK: the metrics per seed of the chunk just checkpointed."""
    lists = {k: np.asarray(v).tolist() for k, v in metrics.items()}
    record = {"chunk": chunk, "metrics": lists, "msr_active_max": np.asarray(msr_active_max).tolist()}
    write_atomic(path / LAST_CHUNK, json.dumps(to_jsonable(record)))


def read_last_chunk(path: Path, chunk: int) -> tuple[dict | None, object]:
    """(metrics per seed, the largest hinge-active fraction per run) of checkpoint `chunk`, from
    LAST_CHUNK; (None, 0.0) where it is of another chunk (a crash between the two writes),
    absent or unreadable."""
    try:
        record = json.loads((path / LAST_CHUNK).read_text())
        if record.get("chunk") != chunk or not isinstance(record.get("metrics"), dict):
            return None, 0.0
        metrics = {k: np.array(v, np.float32) for k, v in record["metrics"].items()}  # None: NaN
        return metrics, np.array(record.get("msr_active_max", 0.0), np.float64)
    except (OSError, ValueError, TypeError, AttributeError):
        return None, 0.0


def previous_summary(path: Path) -> dict:
    """summary.json of the run in `path`, or {} where there is none to read."""
    try:
        return json.loads((path / "summary.json").read_text())
    except (OSError, ValueError):
        return {}
