"""Pipeline.steps: running aggregates of the steps, not a StepResult a frame held."""

from __future__ import annotations

import gc
import weakref

import numpy as np

from mcnd.agent.pipeline import StepLog, StepResult, StepTimings


def tracking_summary(states: list[str]) -> dict:
    """The summary report.json had over the whole list of steps (the reference)."""
    out: dict = {k: states.count(k) for k in ("ok", "weak", "lost")}
    stretches: list[list] = []
    for n, st in enumerate(states):
        if st == "ok":
            continue
        if stretches and stretches[-1][2] == st and stretches[-1][1] == n - 1:
            stretches[-1][1] = n
        else:
            stretches.append([n, n, st])
    out["not_ok"] = stretches
    return out


def _steps(n: int) -> list[StepResult]:
    rng = np.random.default_rng(0)
    states = rng.choice(["ok", "ok", "ok", "weak", "lost"], size=n)
    return [
        StepResult(i, np.eye(4), None, 0, None, StepTimings(total_s=float(rng.random())),
                   track_state=str(st))
        for i, st in enumerate(states)
    ]  # fmt: skip


def test_steplog_gives_the_lists_aggregates():
    steps = _steps(500)
    log = StepLog()
    for r in steps:
        log.append(r)
    assert len(log) == 500 and log.last is steps[-1]
    assert log.tracking() == tracking_summary([r.track_state for r in steps])
    assert np.isclose(log.mean_total_s(), np.mean([r.timings.total_s for r in steps]))
    # an older resume state's list gives the same log; a copy does not move with the log
    old = StepLog.from_steps(steps)
    assert old.tracking() == log.tracking() and len(old) == 500
    snap = log.copy()
    log.append(steps[-1])
    assert len(snap) == 500 and snap.tracking() == old.tracking() != log.tracking()
    assert not StepLog() and StepLog().mean_total_s() is None


def test_steplog_holds_only_the_last_step():
    log = StepLog()
    refs = []
    for r in _steps(50):
        refs.append(weakref.ref(r))
        log.append(r)
        del r
    gc.collect()
    assert sum(ref() is not None for ref in refs) == 1 and refs[-1]() is log.last
