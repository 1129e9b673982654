"""`signals.quiet_pool` stops its workers where their tasks say, and never waits for ever: not for a worker
that got SIGTERM mid-task (it ends the task at its next `raise_if_stopped`, which reports back), nor for one
that died with its task (SIGKILL, out of memory), after `POOL_PATIENCE_SECONDS`."""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest

from ofmpnet import signals


def _stoppable_task(seconds: float) -> int:
    """Sleeps in slices, stopping where asked; its worker's pid."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        signals.raise_if_stopped()
        time.sleep(0.05)
    return os.getpid()


def _stopped_in_time(kill: signal.Signals, limit: float) -> bool:
    """Whether an interrupted quiet_pool, whose one worker got `kill` mid-task, returns within `limit` s."""
    done = threading.Event()

    def body() -> None:
        try:
            with signals.quiet_pool(1) as pool:
                pool.imap_unordered(_stoppable_task, [30.0])
                time.sleep(1.0)  # the worker is mid-task
                os.kill(pool._pool[0].pid, kill)  # the pool's workers have no public handle
                time.sleep(0.2)
                raise KeyboardInterrupt  # the parent's Ctrl-C
        except KeyboardInterrupt:
            done.set()

    thread = threading.Thread(target=body, daemon=True)
    thread.start()
    thread.join(limit)
    return done.is_set()


def test_a_worker_that_got_sigterm_ends_its_task_and_the_pool_stops():
    assert _stopped_in_time(signal.SIGTERM, limit=20)


def test_a_worker_killed_with_its_task_does_not_keep_the_pool_waiting(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setattr(signals, "POOL_PATIENCE_SECONDS", 1.0)
    assert _stopped_in_time(signal.SIGKILL, limit=20)
