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
import threading
from collections.abc import Iterator
from types import FrameType

from ofmpnet.errors import OfmpnetError

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
# How long a stopped `quiet_pool` waits for its workers before it terminates them.
POOL_PATIENCE_SECONDS = 30.0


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


class Stopped(OfmpnetError):
    """Raised in a `quiet_pool` worker by `raise_if_stopped` once its parent stops the pool (or the worker
    got SIGTERM): an Exception, so that the pool hands it back like any task's error and the worker lives on
    to take the next task; an OfmpnetError, one line where it reaches the command line."""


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
        _join(pool, stop)


def _join(pool: multiprocessing.pool.Pool, stop: multiprocessing.synchronize.Event) -> None:
    """Waits for a closed pool's workers. An interrupt meanwhile stops them too and the wait goes on (then it
    is raised). A worker that died with its task (killed, out of memory) never reports back, and the pool
    would wait for it for ever: `POOL_PATIENCE_SECONDS` after the stop, the pool is terminated, its workers idle
    by then, so that no SIGTERM lands in a message on its way."""
    patience = POOL_PATIENCE_SECONDS
    joiner = threading.Thread(target=pool.join, daemon=True)
    joiner.start()
    interrupted: BaseException | None = None
    while joiner.is_alive():
        try:
            joiner.join(patience if stop.is_set() else None)
        except KeyboardInterrupt as error:
            interrupted = interrupted or error
            stop.set()
            continue
        if joiner.is_alive():
            pool.terminate()
            break
    if interrupted is not None:
        raise interrupted


_TERMINATED = False  # a quiet_pool worker's SIGTERM, read by raise_if_stopped


def quiet_worker(stop: multiprocessing.synchronize.Event | None = None) -> None:
    """A pool worker's initializer: SIGINT ignored (Ctrl-C reaches every process of the group; the parent
    decides); SIGTERM (a `kill` of the group, SLURM's pre-emption) noted, for `raise_if_stopped` to end the
    task with, so that the task still reports back (a worker that exits with its task leaves the pool
    waiting for it); `stop`, the parent's request that `raise_if_stopped` reads."""
    global _STOP
    _STOP = stop
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _note_termination)


def _note_termination(signum: int, frame: FrameType | None) -> None:
    global _TERMINATED
    _TERMINATED = True


def raise_if_stopped() -> None:
    """Raises `Stopped` in a `quiet_pool` worker whose parent stops the pool, or that received SIGTERM;
    nothing elsewhere. A task calls it where stopping leaves nothing half-done behind (between two scenes,
    inside the writer that removes its temporary file on an error)."""
    if _TERMINATED or (_STOP is not None and _STOP.is_set()):
        raise Stopped("the pool's parent stopped it" if not _TERMINATED else "the worker received SIGTERM")
