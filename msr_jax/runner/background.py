"""Work the run loop puts on threads: compilations, a waited call, a slow import.

XLA compiles on the host's cores while the main thread initialises or trains, and a
signal interrupts a wait at once where it would wait out a compilation in the main thread.
"""

from __future__ import annotations

import importlib
import threading
import time


class Compiling:
    """`jitted.lower(*abstract).compile()` in a background thread; `result()` waits for the
    executable (raising what the compilation raised), `seconds` is how long it took. `on_lowered()`
    runs in that thread between the two: from there on XLA compiles, without holding the GIL."""

    def __init__(self, jitted, *abstract, on_lowered=None):
        self.seconds, self._out, self._err = 0.0, None, None

        def work():
            t0 = time.perf_counter()
            try:
                lowered = jitted.lower(*abstract)
                if on_lowered is not None:
                    on_lowered()
                self._out = lowered.compile()
            except BaseException as err:  # noqa: BLE001 - re-raised in the caller's thread
                self._err = err
            self.seconds = time.perf_counter() - t0

        self._thread = threading.Thread(target=work, name="chunk-compile", daemon=True)
        self._thread.start()

    def wait(self) -> None:
        self._thread.join()

    def result(self):
        self.wait()
        if self._err is not None:
            raise self._err
        return self._out


def call_waited(fn, *args):
    """`fn(*args)` (a jitted call: its compilation included) in a thread, waited on: a signal
    interrupts the wait at once, where it would wait for a compilation in the main thread."""
    box = {}

    def work():
        try:
            box["out"] = fn(*args)
        except BaseException as err:  # noqa: BLE001 - re-raised in the caller's thread
            box["err"] = err

    thread = threading.Thread(target=work, name="init", daemon=True)
    thread.start()
    thread.join()
    if "err" in box:
        raise box["err"]
    return box["out"]


def import_in_background(module: str) -> threading.Thread:
    """Import `module` in a thread (the caller joins it before use; an import error shows there)."""

    def work():
        try:
            importlib.import_module(module)
        except ImportError:
            pass  # the caller's own import raises it, in its thread

    thread = threading.Thread(target=work, name=f"import-{module}", daemon=True)
    thread.start()
    return thread
