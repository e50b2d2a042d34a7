"""SIGINT and SIGTERM as one line and exit 130 / 143, in every phase of a run.

`handled()` puts our handler in place for the life of a command (or of a library run).
By default the handler raises `Interrupted` at once, wherever the main thread is; inside
`deferred()` (a training chunk, a checkpoint being written or read) it only records the
signal, and `check()` raises it at the next safe point. A signal raised inside code that
swallows exceptions (JAX's `_xla_gc_callback`, where Python prints "Exception ignored") is
recorded all the same, so the next `check()` raises it: a Ctrl-C is never lost, and the
"Exception ignored" report of it is not printed. Only the first signal counts: a second
one while the first is being handled leaves that exit alone.

`phase(name)` names what the process is doing, for the line an interruption prints. For
tests, MSR_JAX_SIGNAL_AT="<phase>:<SIGNAL>" makes the process send itself that signal as it
enters that phase; "<phase>:<SIGNAL>:swallowed" sends it inside a gc callback, as the one
JAX runs, which swallows what the handler raises.

Standard library only: it is in place before the rest of the package (and JAX) is imported.
"""

from __future__ import annotations

import atexit
import contextlib
import gc
import os
import signal
import sys
import threading

SIGNALS = (signal.SIGINT, signal.SIGTERM)
EXIT_CODES = {"SIGINT": 130, "SIGTERM": 143}
HOOK = "MSR_JAX_SIGNAL_AT"


class Interrupted(KeyboardInterrupt):
    """A signal, raised in the main thread; `note` says what it leaves behind."""

    def __init__(self, signame: str = "SIGINT", note: str | None = None):
        super().__init__(signame)
        self.signame, self.note = signame, note

    @property
    def code(self) -> int:
        return EXIT_CODES.get(self.signame, 130)


_state = {"depth": 0, "signal": None, "defer": 0, "phase": "starting", "unraisable": sys.unraisablehook}


def _handler(signum, _frame) -> None:
    if _state["signal"] is not None:
        return  # the first signal's exit is under way
    _state["signal"] = signal.Signals(signum).name
    if not _state["defer"]:
        raise Interrupted(_state["signal"])


def _unraisable(report) -> None:
    if not isinstance(report.exc_value, Interrupted):  # ours is recorded: check() raises it again
        _state["unraisable"](report)


@contextlib.contextmanager
def handled():
    """Our handler for SIGINT and SIGTERM while the block runs (nested: the outer one counts);
    outside the main thread, where Python delivers no signal, nothing changes."""
    if _state["depth"] or threading.current_thread() is not threading.main_thread():
        _state["depth"] += 1
        try:
            yield
        finally:
            _state["depth"] -= 1
        return
    old = {s: signal.signal(s, _handler) for s in SIGNALS}
    _state.update(depth=1, signal=None, defer=0, phase="starting", unraisable=sys.unraisablehook)
    sys.unraisablehook = _unraisable
    try:
        yield
    finally:
        _state["depth"] = 0
        if sys.unraisablehook is _unraisable:  # one wrapped around ours since (checkpoint's filter) stays
            sys.unraisablehook = _state["unraisable"]
        for s, h in old.items():
            signal.signal(s, h)


@contextlib.contextmanager
def deferred():
    """Signals only recorded while the block runs; the caller `check()`s after it."""
    _state["defer"] += 1
    try:
        yield
    finally:
        _state["defer"] -= 1


def received() -> str | None:
    """The name of the signal received since `handled()` began, if any."""
    return _state["signal"]


def check(note: str | None = None) -> None:
    """Raise `Interrupted` if a signal came (also one whose first raise was swallowed)."""
    if _state["signal"] is not None:
        raise Interrupted(_state["signal"], note)


def current_phase() -> str:
    return _state["phase"]


def phase(name: str, hook: bool = True) -> None:
    """Enter phase `name` (see MSR_JAX_SIGNAL_AT for the test hook; `hook` False: only name it,
    as a progress line naming the phase the process is already in)."""
    _state["phase"] = name
    if not hook:
        return
    hook = os.environ.get(HOOK, "").split(":")
    if hook[0] != name or len(hook) < 2:
        return
    signum = getattr(signal, hook[1])
    if hook[2:] == ["swallowed"]:
        sent = []

        def callback(_phase, _info):  # in our collection only: another thread's runs callbacks too
            if not sent and threading.current_thread() is threading.main_thread():
                sent.append(signum)  # before: the handler raises out of raise_signal
                signal.raise_signal(signum)

        gc.callbacks.append(callback)
        try:
            while not sent:  # gc.collect() returns at once while another thread collects
                gc.collect()
        finally:
            gc.callbacks.remove(callback)
    else:
        signal.raise_signal(signum)


def as_process(main) -> None:
    """Run a command's `main()` as the process: its exit status is 0 or the SystemExit's code.
    After a signal the process ends at once, its line said: a compilation in flight (XLA's
    threads) would otherwise hold the exit for as long as it runs. Otherwise it `leave`s."""
    try:
        main()
    except SystemExit as exit_:
        if not isinstance(exit_.code, (int, type(None))):
            raise  # SystemExit("message"): Python's own exit prints it
        (exit_now if received() else leave)(exit_.code or 0)
    leave(0)


def leave(code: int) -> None:
    """End a finished command with `code`: the exit handlers run (JAX's, logging's, the
    multiprocessing pool's) and the output is flushed, but the interpreter is not torn down
    object by object: freeing every compiled program and module that way took 0.9 s of a small
    MJX Reach run's exit on 2 CPU cores, against 0.25-0.27 s in all this way
    (benchmarks/process_exit.py), with nothing left to write."""
    threading._shutdown()  # as Python's own exit does first: idle pools told to stop, non-daemon threads joined
    atexit._run_exitfuncs()
    exit_now(code)


def exit_now(code: int) -> None:
    """End the process with `code` at once, output flushed: a compilation in flight in XLA's
    threads would hold a normal exit for as long as it runs."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(code)
