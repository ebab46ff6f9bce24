"""``rtc bench operator``: the operator's tools measured through the daemon against ``rtc sim`` in lockstep.

Every number comes from a real ``rtc run`` process on the shipped loop config, fed by a real ``rtc sim`` in
lockstep and driven through its control socket (:mod:`rtc.bench.operator_case`); the Strehl is the simulator's
on-axis long exposure after ``--settle`` frames. Each table shows the tool off and on, on the same seeds (the same
turbulence and noise), and the paired difference with its standard error over the seeds.

Groups (``--groups``):

- ``og``: optical-gain tracking (modal dithering in the daemon) under an NCPA of 50 and 100 nm on the science path
  (zeropoint: the NCPA on the loop's modes), a DM shifted by 0.3 actuator pitch, and no perturbation; off, on
  (gains compensated and zeropoints scaled) and, unperturbed, the dither alone (its own cost); the tracked gains
  against push-pull gains at the working point the run reached (``--push-pull``);
- ``gains``: at magnitudes 8 and 12, the best scalar gain against the modal gains ``rtc ctl gains optimise``
  sets from the pseudo-open-loop ring, built with the optical gains taken as 1 or with those the tracker
  measures (its dither on, its compensation off);
- ``predictor``: frozen flow with every layer at 10 and 30 m/s, the integrator against the predictor fitted on
  the ring (``rtc ctl predictor fit``, then ``on``);
- ``shadow``: the loop's latency (median, p99) with no shadow, then with a shadow engine, in one run;
- ``handover``: the CNN loop handed to the unmodulated linear reconstructor (its shadow) and back, plain and
  bumpless, at magnitudes 8 and 4: the switch's DM step the daemon measured (its first frame against the engine
  left, run as the shadow on that frame), against the predicted one and the loop's own frame-to-frame step.

The scalar gain of every case is the best mean Strehl on the tuning seeds (``--tune-seeds``, ``--gains``) at that
system and magnitude; only the report seeds (``--seeds``) are tabulated. Resumable: each case's row is a file in
``OUT/runs``; a rerun keeps them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from rtc.bench.operator_case import Action, OperatorCase, run_case
from rtc.paths import MODELS_DIR

__all__ = ["OperatorConfig", "tuning_cases", "report_cases", "run_operator", "tables", "main"]

GROUPS = ("og", "gains", "predictor", "shadow", "handover")
SWEEP_SETS = ("dm.stroke_um=0.0",)
"""Every case: no DM-saturation interlock (a sweep compares Strehl, and a trip would end the run's loop); the
simulated DM still clips at its stroke."""


@dataclass(frozen=True)
class OperatorConfig:
    """The measurement's settings (the command line's options)."""

    sim: str = "small"
    groups: tuple[str, ...] = GROUPS
    systems: tuple[str, ...] = ("cnn", "linear")
    seeds: tuple[int, ...] = (11, 12, 13, 14)
    tune_seeds: tuple[int, ...] = (1, 2)
    gains: tuple[float, ...] = (0.2, 0.35, 0.5, 0.7, 0.9)
    magnitude: float = 8.0
    gain_magnitudes: tuple[float, ...] = (8.0, 12.0)
    ncpa_nm: tuple[float, ...] = (50.0, 100.0)
    dm_shift: float = 0.3
    winds_m_s: tuple[float, ...] = (10.0, 30.0)
    handover_magnitudes: tuple[float, ...] = (8.0, 4.0)  # the engines' per-frame (noise) mismatch shrinks when bright
    frames: int = 4000
    settle: int = 2000
    fit_frames: int = 1500
    og_probes: int = 10
    og_window: int = 400
    og_amplitude_nm: float = 5.0
    push_pull: bool = True
    push_pull_maps: int = 8          # residual maps the push-pull gains average (each: 2 x n_modes frames)

    def check(self) -> None:
        bad = [g for g in self.groups if g not in GROUPS]
        if bad:
            raise ValueError(f"--groups: unknown {', '.join(bad)} (known: {', '.join(GROUPS)})")
        if not 0 < self.fit_frames + 100 <= self.settle < self.frames:
            raise ValueError("need fit frames + 100 <= settle < frames: the tools act before the long exposure")
        if set(self.seeds) & set(self.tune_seeds):
            raise ValueError("--seeds and --tune-seeds must not share a seed (settings are tuned on other seeds)")


def _og_sets(cfg: OperatorConfig, apply: bool) -> tuple[str, ...]:
    return ("og_tracking.enabled=true", f"og_tracking.probes={cfg.og_probes}", f"og_tracking.window={cfg.og_window}",
            f"og_tracking.amplitude_nm={cfg.og_amplitude_nm!r}", f"og_tracking.apply_gains={str(apply).lower()}",
            f"og_tracking.apply_zeropoint={str(apply).lower()}")


def _ring(cfg: OperatorConfig) -> str:
    return f"modal_gains.pol_ring_frames={cfg.fit_frames}"


def tuning_cases(cfg: OperatorConfig) -> list[OperatorCase]:
    """The scalar-gain scan on the tuning seeds: every system at every magnitude a group uses, and, for the og
    group, the tracked loop too (its compensation divides the designed gain by g: it has its own best gain)."""
    mags = {cfg.magnitude} | (set(cfg.gain_magnitudes) if "gains" in cfg.groups else set()) | \
        (set(cfg.handover_magnitudes) if "handover" in cfg.groups else set())
    systems = set(cfg.systems) | ({"cnn"} if {"shadow", "handover"} & set(cfg.groups) else set())
    cases = [OperatorCase("tune", s, "scalar", seed, m, g, loop_sets=SWEEP_SETS) for s in sorted(systems)
             for m in sorted(mags) for g in cfg.gains for seed in cfg.tune_seeds]
    if "og" in cfg.groups:
        cases += [OperatorCase("tune", s, "og", seed, cfg.magnitude, g, loop_sets=SWEEP_SETS + _og_sets(cfg, True))
                  for s in sorted(cfg.systems) for g in cfg.gains for seed in cfg.tune_seeds]
    return cases


def best_gains(rows: list[dict]) -> dict[tuple[str, float, str], float]:
    """(system, magnitude, tuned loop: "scalar" or "og") -> the gain of the best mean Strehl over the tuning
    seeds."""
    by: dict[tuple[str, float, str], dict[float, list[float]]] = {}
    for r in rows:
        if r["group"] == "tune":
            key = (r["system"], r["magnitude"], r["variant"])
            by.setdefault(key, {}).setdefault(r["gain"], []).append(r["strehl_long"])
    return {k: max(v, key=lambda g: float(np.mean(v[g]))) for k, v in by.items()}


def report_cases(cfg: OperatorConfig, gains: dict[tuple[str, float], float]) -> list[OperatorCase]:
    """Every group's cases on the report seeds, each at its tuned gain."""
    out: list[OperatorCase] = []
    m = cfg.magnitude
    for seed in cfg.seeds:
        for s in cfg.systems:
            g = gains[(s, m, "scalar")]
            if "og" in cfg.groups:
                base = OperatorCase("og", s, "off", seed, m, g, loop_sets=SWEEP_SETS)
                on = replace(base, variant="on", gain=gains[(s, m, "og")], loop_sets=SWEEP_SETS + _og_sets(cfg, True))
                out += [base, replace(base, variant="dither", loop_sets=SWEEP_SETS + _og_sets(cfg, False)), on]
                for pert in [{"ncpa_nm": v} for v in cfg.ncpa_nm] + [{"dm_shift": cfg.dm_shift}]:
                    out += [replace(base, **pert),
                            replace(on, push_pull=cfg.push_pull_maps if cfg.push_pull else 0, **pert)]
            if "gains" in cfg.groups:
                for mag in cfg.gain_magnitudes:
                    base = OperatorCase("gains", s, "scalar", seed, mag, gains[(s, mag, "scalar")],
                                        loop_sets=SWEEP_SETS + (_ring(cfg),))
                    # optimised on the POL of the loop as it is (optical gains taken as 1), and on the POL with the
                    # optical gains the tracker measures (its dither on, its compensation off: the gains alone)
                    opt = replace(base, variant="optimised", actions=(Action(cfg.fit_frames + 50, "gains"),))
                    out += [base, opt, replace(opt, variant="optimised_og",
                                               loop_sets=base.loop_sets + _og_sets(cfg, False))]
            if "predictor" in cfg.groups:
                for w in cfg.winds_m_s:
                    base = OperatorCase("predictor", s, "integrator", seed, m, g, wind_m_s=w,
                                        loop_sets=SWEEP_SETS + (_ring(cfg),))
                    out += [base, replace(base, variant="predictor",
                                          actions=(Action(cfg.fit_frames + 50, "predictor"),))]
        g = gains.get(("cnn", m, "scalar"))
        if g is None:
            continue
        half = cfg.settle + (cfg.frames - cfg.settle) // 2
        stats_ring = f"control.stats_ring={max(16, (cfg.frames - cfg.settle) // 2 - 100)}"
        if "shadow" in cfg.groups:
            for shadow in ("linear_unmod", "cnn"):
                out.append(OperatorCase("shadow", "cnn", shadow, seed, m, g, loop_sets=SWEEP_SETS + (stats_ring,),
                                        actions=(Action(half - 50, "stats", label="stats_off"),
                                                 Action(half, "shadow", _model(cfg, shadow)),
                                                 Action(cfg.frames - 50, "stats", label="stats_on"))))
        if "handover" in cfg.groups:
            shadow = f"shadow.path={json.dumps(_model(cfg, 'linear_unmod'))}"
            for mode in ("plain", "bumpless"):
                for mag in cfg.handover_magnitudes:
                    out.append(OperatorCase("handover", "cnn", mode, seed, mag, gains[("cnn", mag, "scalar")],
                                            loop_sets=SWEEP_SETS + ("handover.max_step_um=10.0", shadow),
                                            actions=(Action(cfg.settle, "handover", mode, label="handover_1"),
                                                     Action(cfg.settle + 250, "watch", label="watch_1"),
                                                     Action(cfg.settle + 300, "handover", mode, label="handover_2"))))
    return out


def _model(cfg: OperatorConfig, system: str) -> str:
    name = {"linear_unmod": "linear_unmod.npz", "cnn": "cnn_fp32.onnx"}[system]
    return str(MODELS_DIR / f"{cfg.sim}_{name}")


def run_operator(cfg: OperatorConfig, out: Path, *, progress: bool = True) -> list[dict[str, Any]]:
    """Tune, then run every report case (rows already in ``OUT/runs`` are kept); returns every row."""
    cfg.check()
    runs = out / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    rows = _run_all(tuning_cases(cfg), cfg, runs, "tuning", progress)
    gains = best_gains(rows)
    return rows + _run_all(report_cases(cfg, gains), cfg, runs, "report", progress)


def _run_all(cases: list[OperatorCase], cfg: OperatorConfig, runs: Path, phase: str, progress: bool) -> list[dict]:
    rows = []
    t0 = time.monotonic()
    for k, case in enumerate(cases):
        path = runs / f"{case.key}.json"
        if path.exists():
            rows.append(json.loads(path.read_text()))
            continue
        row = run_case(case, sim=cfg.sim, frames=cfg.frames, settle=cfg.settle, logdir=runs.parent / "logs")
        path.write_text(json.dumps(row, indent=1))
        rows.append(row)
        if progress:
            print(f"  {phase} {k + 1}/{len(cases)} ({time.monotonic() - t0:.0f} s): {case.key}: on-axis Strehl "
                  f"{row['strehl_long']:.4f}, trips {row['trips']}", file=sys.stderr, flush=True)
    return rows


# ---------------------------------------------------------------------------------------------- tables
def _paired(rows: list[dict], a: str, b: str, value: str = "strehl_long") -> tuple[float, float, int]:
    """Mean and standard error of ``value`` (variant a) - (variant b), paired by seed."""
    va = {r["seed"]: r[value] for r in rows if r["variant"] == a}
    vb = {r["seed"]: r[value] for r in rows if r["variant"] == b}
    d = np.array([va[s] - vb[s] for s in sorted(set(va) & set(vb))], np.float64)
    if not d.size:
        return float("nan"), float("nan"), 0
    return float(d.mean()), float(d.std(ddof=1) / np.sqrt(d.size)) if d.size > 1 else float("nan"), int(d.size)


def _mean(rows: list[dict], variant: str, key: str) -> float:
    v = [r[key] for r in rows if r["variant"] == variant and r.get(key) is not None]
    return float(np.mean(v)) if v else float("nan")


def tables(rows: list[dict], cfg: OperatorConfig) -> tuple[str, list[dict]]:
    """The printed tables and their rows (one object per compared pair: group, system, condition, off/on means,
    paired difference, its standard error and the number of seeds)."""
    report = [r for r in rows if r["group"] != "tune"]
    gains = best_gains(rows)
    lines = [f"loop gains tuned on seeds {', '.join(map(str, cfg.tune_seeds))} over {', '.join(map(str, cfg.gains))}: "
             + ", ".join(f"{s} m{m:g}{'' if v == 'scalar' else ' tracked'} -> {g:g}"
                         for (s, m, v), g in sorted(gains.items())),
             "the DM-saturation interlock is off in every run (dm.stroke_um = 0; the simulated DM still clips)",
             f"reported on seeds {', '.join(map(str, cfg.seeds))}; on-axis long-exposure Strehl at "
             f"{rows[0].get('wavelength_nm', float('nan')) if rows else float('nan'):g} nm over frames "
             f"{cfg.settle}-{cfg.frames}; +- standard error of the paired difference over the seeds"]
    out: list[dict] = []

    def block(title: str, group: str, conds: list[tuple[str, dict]], off: str, on: str,
              extra: tuple[str, ...] = ()) -> None:
        lines.append(f"\n{title}")
        head = f"{'system':<8} {'condition':<22} {off:>11} {on:>11} {'on - off':>18} {'n':>3}"
        lines.append(head + "".join(f" {e:>16}" for e in extra))
        for system in cfg.systems if group not in ("shadow", "handover") else ("cnn",):
            for label, match in conds:
                rs = [r for r in report if r["group"] == group and r["system"] == system
                      and all(r.get(k) == v for k, v in match.items())]
                if not rs:
                    continue
                mo, mn = _mean(rs, off, "strehl_long"), _mean(rs, on, "strehl_long")
                d, se, n = _paired(rs, on, off)
                ex = {e: _mean(rs, on, e) for e in extra}
                lines.append(f"{system:<8} {label:<22} {mo:>11.4f} {mn:>11.4f} {d:>+10.4f} +- {se:.4f} {n:>3}"
                             + "".join(f" {v:>16.4g}" for v in ex.values()))
                out.append({"group": group, "system": system, "condition": label, "off": off, "on": on,
                            "strehl_off": mo, "strehl_on": mn, "difference": d, "standard_error": se, "seeds": n,
                            **ex, "figures": ", ".join(f"{_NAMES.get(k, k)} {v:.3g}" for k, v in ex.items()
                                                       if np.isfinite(v)),
                            "per_seed": {v: {r["seed"]: r["strehl_long"] for r in rs if r["variant"] == v}
                                         for v in (off, on)}})

    m = cfg.magnitude
    if "og" in cfg.groups:
        conds = [("none", {"ncpa_nm": 0.0, "dm_shift": 0.0})] + \
            [(f"NCPA {v:g} nm", {"ncpa_nm": v}) for v in cfg.ncpa_nm] + \
            [(f"DM shift {cfg.dm_shift:g} pitch", {"dm_shift": cfg.dm_shift})]
        block(f"optical-gain tracking, magnitude {m:g} (on = dither + compensation)", "og", conds, "off", "on",
              ("og_mean", "push_pull_og_mean", "og_tracked_minus_push_pull_rms"))
        block("the dither's own cost (no compensation), no perturbation", "og",
              [("none", {"ncpa_nm": 0.0, "dm_shift": 0.0})], "off", "dither")
    if "gains" in cfg.groups:
        for on, how in (("optimised", "optical gains taken as 1"), ("optimised_og", "on the tracked optical gains")):
            block(f"modal gains optimised from telemetry ({how}) against the best scalar gain", "gains",
                  [(f"magnitude {v:g}", {"magnitude": v}) for v in cfg.gain_magnitudes], "scalar", on,
                  ("expected_residual_nm",))
    if "predictor" in cfg.groups:
        block(f"prediction against the integrator, frozen flow, magnitude {m:g}", "predictor",
              [(f"wind {v:g} m/s", {"wind_m_s": v}) for v in cfg.winds_m_s], "integrator", "predictor",
              ("predictor_driven", "ho_rms_nm_median", "tt_rms_nm_median"))
    lines += _latency_lines(report, out) + _handover_lines(report, out)
    return "\n".join(lines), out


_NAMES = {"og_mean": "tracked g (mean)", "push_pull_og_mean": "push-pull g (mean)",
          "og_tracked_minus_push_pull_rms": "rms(tracked - push-pull)", "expected_residual_nm": "expected residual nm",
          "predictor_driven": "modes predicted", "ho_rms_nm_median": "high-order nm", "tt_rms_nm_median": "tip-tilt nm"}
"""How the tables' extra figures are named in the JSON's ``figures`` text."""


def _latency_lines(report: list[dict], out: list[dict]) -> list[str]:
    rs = [r for r in report if r["group"] == "shadow"]
    if not rs:
        return []
    lines = ["\nshadow engine: the loop's latency (wake -> DM post), without then with it, in one run (us)",
             f"{'shadow':<14} {'median off':>11} {'median on':>10} {'p99 off':>9} {'p99 on':>8} {'runs':>6} "
             f"{'skipped':>8} {'cost us':>8} {'n':>3}"]
    for v in sorted({r["variant"] for r in rs}):
        sel = [r for r in rs if r["variant"] == v]
        row = {k: float(np.mean([r[k] for r in sel if k in r])) for k in (
            "latency_off_median_us", "latency_on_median_us", "latency_off_p99_us", "latency_on_p99_us",
            "shadow_runs", "shadow_skipped", "shadow_cost_us")}
        lines.append(f"{v:<14} {row['latency_off_median_us']:>11.1f} {row['latency_on_median_us']:>10.1f} "
                     f"{row['latency_off_p99_us']:>9.1f} {row['latency_on_p99_us']:>8.1f} {row['shadow_runs']:>6.0f} "
                     f"{row['shadow_skipped']:>8.0f} {row['shadow_cost_us']:>8.1f} {len(sel):>3}")
        out.append({"group": "shadow", "system": "cnn", "condition": f"shadow {v}", "off": "no shadow",
                    "on": "shadow", "seeds": len(sel), **row, "figures": (
                        f"latency median {row['latency_off_median_us']:.1f} -> {row['latency_on_median_us']:.1f} us, "
                        f"p99 {row['latency_off_p99_us']:.1f} -> {row['latency_on_p99_us']:.1f} us; shadow "
                        f"{row['shadow_cost_us']:.0f} us, skipped {row['shadow_skipped']:.0f} of "
                        f"{row['shadow_runs'] + row['shadow_skipped']:.0f}")})
    return lines


def _handover_lines(report: list[dict], out: list[dict]) -> list[str]:
    rs = [r for r in report if r["group"] == "handover"]
    if not rs:
        return []
    lines = ["\nhand-over CNN -> linear (unmodulated) -> CNN: the switch's own DM step (the first frame against the "
             "engine left, run as the shadow on that frame), measured and predicted, and the loop's typical "
             "frame-to-frame step (largest actuator, um)",
             f"{'mode, magnitude':<30} {'switch':>14} {'measured':>9} {'predicted':>10} {'typical':>8} {'Strehl':>7} {'n':>3}"]
    for v, mag in [(v, m) for m in sorted({r["magnitude"] for r in rs}) for v in ("plain", "bumpless")]:
        sel = [r for r in rs if r["variant"] == v and r["magnitude"] == mag]
        if not sel:
            continue
        label = f"{v}, magnitude {mag:g}"
        for k in (1, 2):
            row = {name: float(np.mean([r[f"handover_{k}_{name}"] for r in sel
                                        if r.get(f"handover_{k}_{name}") is not None] or [np.nan]))
                   for name in ("switch_step_um", "predicted_step_um", "typical_step_um")}
            row["strehl_long"] = float(np.mean([r["strehl_long"] for r in sel]))
            switch = "CNN -> linear" if k == 1 else "linear -> CNN"
            refused = [r[f"handover_{k}_refused"] for r in sel if r.get(f"handover_{k}_refused")]
            if refused:
                lines.append(f"{label:<30} {switch:>14} refused in {len(refused)} of {len(sel)}: {refused[0][:90]}")
                out.append({"group": "handover", "system": "cnn", "condition": f"{label}: {switch}",
                            "off": "the loop's own step", "on": "the switch's step", "seeds": len(sel),
                            "figures": f"refused: {refused[0]}"})
                continue
            lines.append(f"{label:<30} {switch:>14} {row['switch_step_um']:>9.4f} {row['predicted_step_um']:>10.4f} "
                         f"{row['typical_step_um']:>8.4f} {row['strehl_long']:>7.4f} {len(sel):>3}")
            out.append({"group": "handover", "system": "cnn", "condition": f"{label}: {switch}", "seeds": len(sel),
                        "off": "the loop's own step", "on": "the switch's step", **row, "figures": f"switch step {row['switch_step_um']:.4f} um (predicted "
                                          f"{row['predicted_step_um']:.4f}), the loop's typical step "
                                          f"{row['typical_step_um']:.4f} um"})
    return lines


# ---------------------------------------------------------------------------------------------- command line
def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split(",") if v.strip())


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(v) for v in text.split(",") if v.strip())


def _parser() -> argparse.ArgumentParser:
    d = OperatorConfig()
    p = argparse.ArgumentParser(prog="rtc bench operator", description=__doc__.split("\n\n")[0])
    p.add_argument("--sim", default=d.sim, help=f"simulator config and loop size (default {d.sim}; or magaox)")
    p.add_argument("--groups", default=",".join(d.groups), help=f"comma list of {', '.join(GROUPS)}")
    p.add_argument("--systems", default=",".join(d.systems), help="comma list of cnn (unmodulated), linear "
                   "(modulated) (default both)")
    p.add_argument("--seeds", type=_ints, default=d.seeds, help="report seeds, comma list (default 11,12,13,14)")
    p.add_argument("--tune-seeds", type=_ints, default=d.tune_seeds, help="seeds the scalar gain is tuned on "
                   "(default 1,2)")
    p.add_argument("--gains", type=_floats, default=d.gains, help="scalar gains scanned (default 0.2,0.35,0.5,0.7,0.9)")
    p.add_argument("--frames", type=int, default=d.frames, help=f"frames per run (default {d.frames})")
    p.add_argument("--settle", type=int, default=d.settle, help=f"frames before the long exposure (default {d.settle})")
    p.add_argument("--fit-frames", type=int, default=d.fit_frames,
                   help=f"POL ring length, and the frames the tools are fitted on (default {d.fit_frames})")
    p.add_argument("--no-push-pull", action="store_true", help="skip the push-pull optical gains of the og group")
    p.add_argument("--push-pull-maps", type=int, default=d.push_pull_maps,
                   help=f"residual maps per push-pull estimate (default {d.push_pull_maps}; each costs 2 x modes "
                   "frames: fewer at MagAO-X size)")
    p.add_argument("--out", type=Path, default=Path("operator"), help="rows and logs (default ./operator)")
    p.add_argument("--json", type=Path, default=None, help="write the compared pairs (one object each) and every "
                   "run here")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    cfg = OperatorConfig(sim=a.sim, groups=tuple(g for g in a.groups.split(",") if g),
                         systems=tuple(s for s in a.systems.split(",") if s), seeds=a.seeds, tune_seeds=a.tune_seeds,
                         gains=a.gains, frames=a.frames, settle=a.settle, fit_frames=a.fit_frames,
                         push_pull=not a.no_push_pull, push_pull_maps=a.push_pull_maps)
    try:
        cfg.check()
    except ValueError as exc:
        print(f"rtc bench operator: {exc}", file=sys.stderr)
        return 2
    from rtc.bench.machine import describe, header_lines

    info = describe()
    print("\n".join(header_lines(info)))
    print(f"settings: sim {cfg.sim}, groups {', '.join(cfg.groups)}, systems {', '.join(cfg.systems)}, "
          f"{cfg.frames} frames (long exposure from {cfg.settle}), tools fitted on {cfg.fit_frames} frames, "
          f"lockstep clock; rtc run (shipped loop configs) against rtc sim, one pair of processes per case")
    try:
        rows = run_operator(cfg, a.out, progress=not a.quiet)
    except (RuntimeError, TimeoutError, OSError) as exc:
        print(f"rtc bench operator: {exc}", file=sys.stderr)
        return 1
    text, pairs = tables(rows, cfg)
    print(text)
    if a.json:  # one object per compared pair, each saying the machine and settings; the runs stay in OUT/runs
        a.json.parent.mkdir(parents=True, exist_ok=True)
        stamp = {"machine": info, "settings": {k: str(v) if isinstance(v, Path) else v for k, v in vars(a).items()},
                 "gains": {f"{s} m{m:g} {v}": g for (s, m, v), g in best_gains(rows).items()}}
        a.json.write_text(json.dumps([{**p, **stamp} for p in pairs], indent=1, default=str))
        print(f"json: {a.json}")
    return 0
