"""ofmpnet.timing.best_seconds: warm-up calls untimed, then the best of the timed ones, as a plain loop
would take it (a fake clock makes each call's duration exact)."""

from __future__ import annotations

import pytest

from ofmpnet import timing


def test_the_best_of_the_timed_calls_after_the_warm_up(monkeypatch: pytest.MonkeyPatch):
    now = [0.0]
    durations = iter([30.0, 20.0, 4.0, 2.0, 3.0])  # 2 warm-up calls (slow: first-call costs), then 3 timed
    calls = []

    def run() -> None:
        calls.append(len(calls))
        now[0] += next(durations)

    monkeypatch.setattr(timing.time, "perf_counter", lambda: now[0])
    assert timing.best_seconds(run, repeat=3, warmup=2) == 2.0
    assert len(calls) == 5  # every call made, none twice


def test_a_plain_loop_and_the_timer_agree_on_a_real_call():
    """Within a factor of 3 of a plain loop's best over the same work (a few milliseconds of it), either way: the
    timer adds no cost of its own and loses none of the call's."""
    import time

    def work() -> None:
        sum(range(300_000))

    plain = float("inf")
    for _ in range(20):
        start = time.perf_counter()
        work()
        plain = min(plain, time.perf_counter() - start)
    timed = timing.best_seconds(work, repeat=20)
    assert plain / 3 <= timed <= 3 * plain, (timed, plain)


def test_nonsense_counts_are_refused():
    with pytest.raises(ValueError, match="repeat must be at least 1"):
        timing.best_seconds(lambda: None, repeat=0)
