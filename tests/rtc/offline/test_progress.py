"""The progress bar: resumed units do not inflate the rate, slow rates are not printed as 0."""

from __future__ import annotations

import io

from rtc.offline import progress


def test_resumed_units_are_not_in_the_rate_and_slow_rates_show(monkeypatch):
    t = iter([100.0, 100.0, 110.0])
    monkeypatch.setattr(progress.time, "monotonic", lambda: next(t))
    out = io.StringIO()
    bar = progress.Progress(10, "sweep", "runs", stream=out)
    bar.resume(5)                    # at t = 100, elapsed 0: no rate yet
    bar.update(1)                    # one new run in 10 s
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("sweep [") and "5/10 runs 0 runs/s" in lines[0] and "eta nan s" in lines[0]
    assert "6/10 runs 0.1 runs/s" in lines[1] and "eta 40 s" in lines[1]
