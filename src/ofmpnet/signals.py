"""The signals that stop a command, SIGINT (Ctrl-C) and SIGTERM (`kill`, SLURM's notice before it pre-empts
a job), as exceptions or as a flag, so that a command stops with one line and its writes clean up.

`raising_signals` makes them raise `Interrupted` (SIGTERM would otherwise end the process without running a
single `finally`, so `atomic_path` could not remove its temporary file); `deferred_signals` records them
instead, for work that stops at a boundary of its own (a training step); `quiet_pool` starts a process pool
whose workers leave the decision to their parent.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.pool
import multiprocessing.synchronize
import os
import signal
import sys
from collections.abc import Iterator
from types import FrameType

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM, raised in the main thread by `raising_signals`. A KeyboardInterrupt, so that
    libraries treat it as Ctrl-C; `exit_status` is the shell's 128 + the signal's number."""

    def __init__(self, signum: int, detail: str = "") -> None:
        super().__init__(signum, detail)
        self.signum = signum
        self.detail = detail

    @property
    def exit_status(self) -> int:
        return 128 + self.signum

    def __str__(self) -> str:
        return f"interrupted by {signal.Signals(self.signum).name}" + (f" {self.detail}" if self.detail else "")


def _raise_interrupted(signum: int, frame: FrameType | None) -> None:
    raise Interrupted(signum)


@contextlib.contextmanager
def _handlers(handler: signal.Handlers | object) -> Iterator[None]:
    """`handler` for the stop signals in the block; the previous handlers after it."""
    previous = {signum: signal.getsignal(signum) for signum in STOP_SIGNALS}
    for signum in STOP_SIGNALS:
        signal.signal(signum, handler)
    try:
        yield
    finally:
        for signum, old in previous.items():
            signal.signal(signum, old)


def raising_signals() -> contextlib.AbstractContextManager[None]:
    """SIGINT and SIGTERM raise `Interrupted` in the block (in the main thread)."""
    return _handlers(_raise_interrupted)


class DeferredSignals:
    """The first stop signal received in a `deferred_signals` block: `signum` (None before any). Later ones
    are ignored, and so are all of them in processes forked in the block (DataLoader workers: the parent
    stops them)."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._pid = os.getpid()

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        if os.getpid() == self._pid and self.signum is None:
            self.signum = signum


@contextlib.contextmanager
def deferred_signals() -> Iterator[DeferredSignals]:
    """SIGINT and SIGTERM are recorded in the yielded DeferredSignals, not raised, in the block: for work
    that polls it and stops where its state is whole."""
    received = DeferredSignals()
    with _handlers(received):
        yield received


class Stopped(Exception):
    """Raised in a `quiet_pool` worker by `raise_if_stopped` once its parent stops the pool: an Exception, so
    that the pool hands it back like any task's error and the worker lives on to take the next task."""


_STOP: multiprocessing.synchronize.Event | None = None  # a quiet_pool worker's stop request


@contextlib.contextmanager
def quiet_pool(processes: int) -> Iterator[multiprocessing.pool.Pool]:
    """A pool of `processes` spawned workers that leave Ctrl-C to this process (a terminal sends SIGINT to
    the whole process group; `quiet_worker`) and stop at a point of their own choosing. On an error or an
    interrupt in the block, this process asks them to stop (`raise_if_stopped`, which their tasks call where
    their writes can clean up) and waits for them, rather than `terminate` them: a SIGTERM landing while a
    worker writes a result to the pool's pipe leaves half a message there, on which the pool's result thread
    then waits forever. SIGINT is blocked while they start, and a blocked signal stays blocked across fork
    and exec, so that one arriving while a worker still imports cannot print its traceback there; this
    process receives it once the pool is up, and the pool stops."""
    context = multiprocessing.get_context("spawn")
    stop = context.Event()
    held = hasattr(signal, "pthread_sigmask")  # not on Windows, where there is no process group to signal
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT}) if held else None
    try:
        pool = context.Pool(processes, initializer=quiet_worker, initargs=(stop,))
    except BaseException:
        if held:
            signal.pthread_sigmask(signal.SIG_SETMASK, previous)
        raise
    try:
        if held:  # a SIGINT held back is raised here, inside the block that stops the pool
            signal.pthread_sigmask(signal.SIG_SETMASK, previous)
        yield pool
    except BaseException:
        stop.set()
        raise
    finally:
        pool.close()  # queued tasks stop at once once `stop` is set; else they run to their end
        pool.join()


def quiet_worker(stop: multiprocessing.synchronize.Event | None = None) -> None:
    """A pool worker's initializer: SIGINT ignored (Ctrl-C reaches every process of the group; the parent
    decides), SIGTERM (`kill`) a quiet exit that still runs `finally` blocks; `stop`, the parent's request
    that `raise_if_stopped` reads."""
    global _STOP
    _STOP = stop
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))


def raise_if_stopped() -> None:
    """Raises `Stopped` in a `quiet_pool` worker whose parent stops the pool; nothing elsewhere. A task calls
    it where stopping leaves nothing half-done behind (between two scenes, inside the writer that removes
    its temporary file on an error)."""
    if _STOP is not None and _STOP.is_set():
        raise Stopped("the pool's parent stopped it")
