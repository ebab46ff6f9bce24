"""The closed-loop sweeps of ``rtc eval``: Strehl vs magnitude (``closed-loop``) and robustness, as reports.

Where it sits: between :mod:`rtc.cli.eval` and the sweeps (:mod:`rtc.offline.closed_loop`,
:mod:`rtc.offline.robustness`, both resumable from their ``OUT/runs``). Each ``run_*`` checks its arguments
(:class:`~rtc.offline.eval_report.EvalUsageError` before any run), sweeps, and returns an
:class:`~rtc.offline.eval_report.EvalReport` with the table, the JSON rows and the figures titled with what ran.
The text forms of the command line (``R0:WIND[:LWE]`` seeing, ``MAG:G,G,...`` gains, ``A:B`` pairs) are read here
too. Where the runs go is a :class:`rtc.offline.runs.Backend` (local processes, or Dask).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from rtc.offline.eval_report import EvalReport, Figure, check_arguments, rates_text

if TYPE_CHECKING:
    from rtc.offline.closed_loop import SweepConfig
    from rtc.offline.robustness import RobustnessConfig
    from rtc.offline.runs import Backend

__all__ = [
    "closed_loop_problems",
    "closed_loop_title",
    "parse_gains_at",
    "parse_pairs",
    "parse_seeing",
    "robustness_title",
    "run_closed_loop",
    "run_robustness",
]


def parse_seeing(items: Sequence[str]) -> tuple[tuple[float, ...], ...]:
    """``["0.16:1", "0.1:2:50"]`` -> ``((0.16, 1.0), (0.1, 2.0, 50.0))``; an unreadable item gives ``((),)``,
    which :func:`closed_loop_problems` reports."""
    try:
        return tuple(tuple(float(v) for v in item.split(":")) for item in items)
    except ValueError:
        return ((),)


def parse_gains_at(items: Sequence[str]) -> tuple[tuple[float, tuple[float, ...]], ...]:
    """``["4:0.7,0.9"]`` -> ``((4.0, (0.7, 0.9)),)``; an unreadable item gives ``((nan, ()),)``, which
    :func:`closed_loop_problems` reports."""
    try:
        return tuple((float(m), tuple(float(g) for g in gs.split(",")))
                     for m, gs in (item.split(":") for item in items))
    except ValueError:
        return ((math.nan, ()),)


def parse_pairs(items: Sequence[str]) -> tuple[tuple[str, str], ...]:
    """``["cnn-pair-unmod:linear-mod"]`` -> ``(("cnn-pair-unmod", "linear-mod"),)``; an item without exactly one
    ``:`` gives the pair ``("", "")``, which :func:`closed_loop_problems` reports."""
    out = []
    for item in items:
        parts = item.split(":")
        out.append((parts[0], parts[1]) if len(parts) == 2 else ("", ""))
    return tuple(out)


def closed_loop_problems(cfg: SweepConfig, workers: int = 1, backend: Backend | None = None) -> list[str]:
    """What keeps a :class:`rtc.offline.closed_loop.SweepConfig` from running with ``workers`` processes (or on
    ``backend``), as one message listing the forms, then one message per problem of the seeds, the pairs and the
    backend (empty: it can run)."""
    from rtc.offline.closed_loop import SYSTEM_NAMES

    bad = [s for s in cfg.systems if s not in SYSTEM_NAMES]
    bad_gains = any(not gs or math.isnan(m) or min(gs) < 0 for m, gs in cfg.gains_at)
    if (bad or any(len(s) not in (2, 3) for s in cfg.seeing) or bad_gains or cfg.frames <= cfg.settle
            or workers < 1 or not all(0.0 < c <= 1.0 for c in cfg.controlled)
            or not all(f == 0.0 or 1.0 <= f <= 1e5 for f in cfg.frame_rates)):
        return [(f"bad arguments (systems {bad or 'ok'}, --seeing R0:WIND[:LWE], --gains-at MAG:G,G,..., "
                 "--controlled in (0, 1], --frame-rates 0 or 1-1e5 Hz, --frames > --settle, --workers >= 1)")]
    return cfg.seed_problems() + (backend.problems() if backend is not None else [])


def closed_loop_title(cfg: SweepConfig) -> str:
    """The figures' title: config, frame rate(s), frames, seeds (tuning and held-out ones where they differ), and
    what was optimised per point."""
    from rtc.offline.closed_loop import seeds_text

    rates = rates_text(cfg.frame_rates)
    best = ["loop gain"] + ([f"frame rate ({rates})"] if len(cfg.frame_rates) > 1 else []) + (
        [f"fraction of modes controlled ({', '.join(f'{c:g}' for c in cfg.controlled)})"]
        if len(cfg.controlled) > 1 else []) + (
        [f"high-order factor (linear + modulated: {', '.join(f'{h:g}' for h in cfg.high_order_factors)})"]
        if len(cfg.high_order_factors) > 1 and "linear-mod" in cfg.systems else []) + (
        [f"MMSE regularisation (linear: {', '.join(f'{a:g}' for a in cfg.mmse)})"] if len(cfg.mmse) > 1 else [])
    return (f"Closed loop, {cfg.sim} config, lockstep"
            + (f" at {rates}" if len(cfg.frame_rates) == 1 else "")
            + f", {cfg.frames} frames ({cfg.settle} settling)"
            + (f"\nsettings tuned on seeds {seeds_text(cfg.tune_seeds)}, reported on {len(cfg.report_seeds)} "
               f"held-out seeds {seeds_text(cfg.report_seeds)}" if cfg.held_out
               else f", seeds {', '.join(map(str, cfg.seeds))}")
            + "\nbest per point of: " + ("; " if len("; ".join(best)) < 80 else ";\n").join(best))


def run_closed_loop(cfg: SweepConfig, out: str | Path, *, workers: int = 2, progress: bool = True,
                    backend: Backend | None = None) -> EvalReport:
    """Sweep ``cfg`` (a :class:`rtc.offline.closed_loop.SweepConfig`) into ``out`` (on ``backend``, default
    ``workers`` local processes): the best setting per point, chosen on the tuning seeds and reported on the
    held-out ones where ``cfg`` has them (``OUT/closed_loop.json``, the rows ``rtc eval budget --gains-from``
    reads, each with its seeds, standard error and paired differences), its table (and the petal table of ELT-toy
    runs), and ``strehl_vs_magnitude.png`` (and ``petals.png``)."""
    from rtc.offline.closed_loop import (
        default_pairs,
        petal_table,
        photons_per_subaperture,
        plot,
        plot_petals,
        summarise,
        sweep,
        table,
    )
    from rtc.offline.runs import Backend

    backend = backend or Backend(workers=workers)
    check_arguments(closed_loop_problems(cfg, backend.workers, backend))
    out = Path(out)
    runs = sweep(cfg, out, progress=progress, backend=backend)
    rows = summarise(runs, tune_seeds=cfg.tune_seeds, report_seeds=cfg.report_seeds,
                     pairs=cfg.pairs or default_pairs(cfg.systems))
    title = closed_loop_title(cfg)
    petals = any("petal_rms_nm_mean" in r for r in rows)
    text = table(rows, show_rate=len(cfg.frame_rates) > 1) + (f"\n{petal_table(rows)}" if petals else "")
    figures = [Figure(out / "strehl_vs_magnitude.png",
                      lambda p: plot(rows, p, title, photons=photons_per_subaperture(cfg.sim)))]
    if petals:
        figures.append(Figure(out / "petals.png", lambda p: plot_petals(rows, p, title + ", ELT-toy petals")))
    return EvalReport(text, rows, out / "closed_loop.json", tuple(figures))


def robustness_title(cfg: RobustnessConfig, rows: list[dict]) -> str:
    """The table's and figure's title: config, magnitude, r0 (of the first row), seeds, frames, how the gain was
    chosen, and the optical-gain variants that ran."""
    r0 = rows[0]["r0_m"] if rows else float("nan")
    seeds = f"seed{'s' if len(cfg.seeds) > 1 else ''} {', '.join(map(str, cfg.seeds))}"
    gains = (f"gain: best of {', '.join(f'{g:g}' for g in cfg.gains)} per case" if cfg.gains
             else "gain: per system, the best of the closed-loop sweep at this magnitude")
    return (f"Robustness, {cfg.sim} config, magnitude {cfg.magnitude:g}, r0 {r0:g} m at 500 nm, {seeds}, "
            f"{cfg.frames} frames ({cfg.settle} settling), lockstep 2 kHz\n{gains}"
            + (f"\ndashed: NCPA zeropoint × modal optical gain ({cfg.og_iterations} estimate(s), ±{cfg.og_eps_nm:g} "
               f"nm push-pull, {cfg.og_maps} maps, {'noisy' if cfg.og_noisy else 'noiseless'} frames)"
               if cfg.og_compensation else "")
            + (f"\ndotted: optical gains tracked in the run ({cfg.track_probes} modes dithered at "
               f"{cfg.track_amplitude_nm:g} nm near Nyquist, {cfg.track_window}-frame windows)"
               if cfg.og_tracking else ""))


def run_robustness(cfg: RobustnessConfig, out: str | Path, *, workers: int = 2, json_path: str | Path | None = None,
                   png: str | Path | None = None, progress: bool = True, backend: Backend | None = None) -> EvalReport:
    """Sweep ``cfg`` (a :class:`rtc.offline.robustness.RobustnessConfig`) into ``out`` (on ``backend``, default
    ``workers`` local processes): its table, the rows as JSON (default ``OUT/robustness.json``) and the figure
    (default ``OUT/robustness.png``)."""
    from rtc.offline.robustness import plot, sweep, table
    from rtc.offline.runs import Backend

    backend = backend or Backend(workers=workers)
    check_arguments(cfg.problems() + backend.problems())
    out = Path(out)
    rows = sweep(cfg, out, progress=progress, backend=backend)
    title = robustness_title(cfg, rows)
    figure = Figure(Path(png) if png else out / "robustness.png", lambda p: plot(rows, p, title))
    return EvalReport(f"{title}\n{table(rows)}", rows, Path(json_path) if json_path else out / "robustness.json",
                      (figure,))
