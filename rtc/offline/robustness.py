"""Closed-loop robustness: DM misregistration, WFS pupil shift and non-common-path aberrations, per system.

Where it sits: behind ``rtc eval robustness`` (:mod:`rtc.cli.eval`), on the lockstep loop of
:func:`rtc.offline.loopsim.simulate` with the systems of :mod:`rtc.offline.closed_loop`. One perturbation at a
time, the others nominal; the reconstructors, the modal basis and the M2C stay the calibrated (nominal) ones:

- ``dm_shift``: the DM actuator grid shifted along x by ``value`` actuator pitches (``misregistration.dm_shift_act``);
- ``dm_rotation``: the grid rotated about the pupil centre by ``value`` degrees (``misregistration.dm_rotation_deg``);
- ``wfs_shift``: the four pupil images shifted along x on the WFS detector by ``value`` detector pixels;
- ``ncpa``: a static power-law aberration (tip-tilt free) of ``value`` nm rms on the science path only (seeded),
  compensated as real systems do: the controller's zeropoint is minus its projection on the controlled modes, so
  the loop converges to a WFS-path residual that cancels it on the science path; how well a reconstructor reaches
  that working point (the pyramid's optical gain) decides the Strehl. Its out-of-band part, which no DM command
  removes, is reported as ``ncpa_oob_nm``; ``offset_reached`` is the mean WFS-path residual projected on the
  offset (1: reached; above 1: overshoot, as when the sensor's optical gain is below 1) and ``offset_error_nm``
  its distance from the offset. With ``og_compensation`` every NCPA case also runs with the zeropoint scaled by
  the modal optical gains measured at that system's working point (:mod:`rtc.offline.optical_gain`:
  ``zeropoint_i = g_i offset_i``, g first at the nominal working point, then re-measured at the one the scaled
  zeropoint reaches, ``og_iterations`` estimates in all); those rows carry ``og_compensation: true`` and the gains.
  With ``og_tracking`` every NCPA case also runs with the gains tracked during the run from its own telemetry
  (:mod:`rtc.offline.og_tracking`: a small near-Nyquist dither on a few modes, demodulated every window; the
  zeropoint starts plain and follows the gains); those rows carry ``og_tracking: true``.

Runs are one JSON each under ``out/runs/`` (resumable); with several gains the best long exposure per case wins.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rtc.offline.closed_loop import BASE_SYSTEMS, SYSTEMS
from rtc.offline.runs import Backend, run_missing
from sim_hw.science import NCPA_SEED

__all__ = ["KINDS", "BEST_GAINS", "RobustnessConfig", "RunSpec", "run_one", "sweep", "choose", "table", "plot",
           "og_tracker", "zeropoint_mode"]

KINDS = {"dm_shift": ("pitch", "DM shift along x (actuator pitch)"), "dm_rotation": ("deg", "DM rotation (deg)"),
         "wfs_shift": ("px", "WFS pupil shift along x (detector px)"), "ncpa": ("nm", "NCPA (nm rms)")}
"""kind -> (unit, axis label)."""

BEST_GAINS = {"small": {4.0: (0.9, 0.9, 0.3), 8.0: (0.7, 0.7, 0.3), 11.0: (0.3, 0.3, 0.3), 12.0: (0.2, 0.2, 0.15),
                        13.0: (0.15, 0.15, 0.15)}}
"""sim -> magnitude -> best gains (cnn-unmod, linear-mod, linear-unmod), from an ``rtc eval closed-loop`` sweep of
models whose crops had a 2-pixel zero border. The shipped (border-0) models' sweep
(``docs/benchmarks/closed_loop_small.json``) gives the same gains at magnitudes 8-12 for the two systems that close
(0.7 / 0.7 at 8); its CNN's best is 0.7 at magnitude 4 and 0.1 at 13."""


@dataclass(frozen=True)
class RobustnessConfig:
    """What ``rtc eval robustness`` runs (empty ``gains``: :data:`BEST_GAINS`)."""

    sim: str = "small"
    systems: tuple[str, ...] = BASE_SYSTEMS
    magnitude: float = 8.0
    seeds: tuple[int, ...] = (1,)
    gains: tuple[float, ...] = ()
    dm_shift: tuple[float, ...] = (0.0, 0.1, 0.2, 0.3, 0.5)
    dm_rotation: tuple[float, ...] = (0.0, 1.0, 2.0, 4.0)
    wfs_shift: tuple[float, ...] = (0.0, 0.25, 0.5)
    ncpa: tuple[float, ...] = (0.0, 25.0, 50.0, 100.0)
    ncpa_index: float = 3.0
    """PSD power-law index of the NCPA map (PSD ~ k^-index)."""
    leak: float = 0.01
    og_compensation: bool = False
    """Also run every NCPA case with the zeropoint scaled by the measured optical gains."""
    og_iterations: int = 2
    og_eps_nm: float = 10.0
    og_maps: int = 8
    og_noisy: bool = False
    og_tracking: bool = False
    """Also run every NCPA case with the optical gains tracked during the run (modal dithering)."""
    track_probes: int = 10
    track_amplitude_nm: float = 5.0
    track_window: int = 400
    frames: int = 2000
    settle: int = 500
    models_dir: str = ""

    def problems(self) -> list[str]:
        """What is wrong with this config, in words (empty: it can run)."""
        out = []
        bad = [s for s in self.systems if s not in SYSTEMS]
        if bad or not self.systems:
            out.append(f"systems must be from {', '.join(SYSTEMS)} (got {', '.join(self.systems) or 'none'})")
        if not 0 <= self.settle < self.frames:
            out.append("need 0 <= settle < frames")
        for kind, lo, hi in (("dm_shift", -2, 2), ("dm_rotation", -45, 45), ("wfs_shift", -2, 2), ("ncpa", 0, 1e4)):
            if any(not lo <= v <= hi for v in getattr(self, kind)):
                out.append(f"{kind} values must lie in [{lo:g}, {hi:g}] {KINDS[kind][0]}")
        if any(g <= 0 for g in self.gains):
            out.append("gains must be > 0")
        if self.og_iterations < 1 or self.og_maps < 1 or not 0 < self.og_eps_nm <= 100:
            out.append("need og_iterations >= 1, og_maps >= 1 and 0 < og_eps_nm <= 100 nm")
        if self.track_probes < 1 or not 0 < self.track_amplitude_nm <= 100 or self.track_window < 16:
            out.append("need track_probes >= 1, 0 < track_amplitude_nm <= 100 nm and track_window >= 16 frames")
        if not out:
            try:
                for s in self.systems:
                    self.gains_for(s)
            except ValueError as exc:
                out.append(str(exc))
        return out

    def gains_for(self, system: str) -> tuple[float, ...]:
        if self.gains:
            return self.gains
        table = BEST_GAINS.get(Path(self.sim).stem, {})
        if self.magnitude not in table:
            raise ValueError(f"no best gain known for sim {self.sim!r} at magnitude {self.magnitude:g} "
                             f"(known: {sorted(table) or 'none'}); give --gains")
        if system not in BASE_SYSTEMS:  # the columns of BEST_GAINS
            raise ValueError(f"no best gain known for {system!r}; give --gains")
        return (table[self.magnitude][BASE_SYSTEMS.index(system)],)


@dataclass(frozen=True)
class RunSpec:
    system: str
    kind: str
    value: float
    seed: int
    gain: float
    og: bool = False
    """NCPA zeropoint scaled by the measured optical gains."""
    track: bool = False
    """NCPA zeropoint scaled by the optical gains tracked during the run."""

    @property
    def key(self) -> str:
        return (f"{self.system}_{self.kind}{self.value:g}_s{self.seed}_g{self.gain:g}" + ("_og" if self.og else "")
                + ("_track" if self.track else ""))


def _run_kind(kind: str, value: float) -> tuple[str, float]:
    """Every zero perturbation is the same nominal run."""
    return ("nominal", 0.0) if value == 0 else (kind, float(value))


def _specs(cfg: RobustnessConfig) -> list[RunSpec]:
    out = {}
    for system in cfg.systems:
        for kind in KINDS:
            for value in getattr(cfg, kind):
                for seed in cfg.seeds:
                    for gain in cfg.gains_for(system):
                        for og, track in _og_variants(cfg, kind):
                            spec = RunSpec(system, *_run_kind(kind, value), seed, gain, og and value != 0,
                                           track and value != 0)
                            out[spec.key] = spec
                    if kind == "ncpa" and value != 0:  # offset_reached is measured against the nominal run
                        for gain in cfg.gains_for(system):
                            spec = RunSpec(system, "nominal", 0.0, seed, gain)
                            out.setdefault(spec.key, spec)
    return list(out.values())


def _og_variants(cfg: RobustnessConfig, kind: str) -> tuple[tuple[bool, bool], ...]:
    """(measured optical gains, tracked optical gains) variants of a case: plain, then each one asked for."""
    if kind != "ncpa":
        return ((False, False),)
    return (((False, False),) + (((True, False),) if cfg.og_compensation else ())
            + (((False, True),) if cfg.og_tracking else ()))


def zeropoint_mode(row: dict) -> str:
    """How a row's NCPA zeropoint was set: "plain", "og" (gains measured before closing) or "tracked"."""
    return "tracked" if row.get("og_tracking") else "og" if row.get("og_compensation") else "plain"


def ncpa_map(bench: Any, rms_nm: float, index: float, seed: int) -> np.ndarray:
    """The static science-path aberration of a run (:func:`sim_hw.science.ncpa_map` on the bench's pupil, seeded
    by the run's seed)."""
    from sim_hw.science import ncpa_map as science_ncpa

    return science_ncpa(bench.mask, rms_nm, index, seed)


def run_one(spec: RunSpec, cfg: RobustnessConfig) -> dict[str, Any]:
    """One closed-loop run of one perturbation."""
    from rtc.offline.closed_loop import load_system
    from rtc.offline.loopsim import engine_reconstructor, simulate
    from sim_hw import build_bench, load_sim_config

    over: dict[str, Any] = {"photons": {"magnitude": cfg.magnitude}}
    mis = {"dm_shift": {"dm_shift_act": [spec.value, 0.0]}, "dm_rotation": {"dm_rotation_deg": spec.value},
           "wfs_shift": {"wfs_pupil_shift_px": [spec.value, 0.0]}}.get(spec.kind)
    if mis:
        over["misregistration"] = mis
    bench = build_bench(load_sim_config(cfg.sim, over), spec.seed)
    engine = load_system(spec.system, cfg.sim, cfg.models_dir)
    n = engine.n_modes
    modulated, reconstruct = SYSTEMS[spec.system][1], engine_reconstructor(engine)
    zp = ncpa = tracker = None
    extra: dict[str, Any] = {}
    if spec.kind == "ncpa":
        ncpa = ncpa_map(bench, spec.value, cfg.ncpa_index, spec.seed)
        coeffs = bench.modes.project(ncpa)[:n]
        zp = -coeffs      # the WFS-path residual the loop must hold so that the DM cancels the NCPA
        inband = float(np.linalg.norm(coeffs))
        extra = {"ncpa_inband_nm": round(inband, 2), "ncpa_oob_nm": round(float(np.sqrt(max(
            spec.value**2 - inband**2, 0.0))), 2), "offset": [round(float(v), 3) for v in zp]}
        if spec.og:
            zp, og = og_zeropoint(bench, modulated, reconstruct, n, zp, spec, cfg)
            extra |= og
        if spec.track:
            tracker = og_tracker(bench, n, zp, cfg)
    res = simulate(bench, modulated, reconstruct, n, gain=spec.gain, leak=cfg.leak, frames=cfg.frames,
                   settle=cfg.settle, zeropoint=zp, science_opd_nm=ncpa, record=True, tracker=tracker)
    s = res.summary()
    if tracker is not None:
        extra |= {"og_mean": round(float(np.mean(tracker.gains)), 4), "og_windows": len(tracker.history),
                  "og_history": [h["mean_gain"] for h in tracker.history],
                  "og_gains": [round(float(g), 3) for g in tracker.gains], "og_probed_modes": tracker.modes.tolist(),
                  "og_track_amplitude_nm": cfg.track_amplitude_nm, "og_track_window": cfg.track_window}
    kept = res.resid_modes[:len(res.resid_rms_nm)]
    # mean WFS-path modal residual: what the offset moved it by, once the nominal run's mean is taken off
    extra["wfs_mean_modes"] = [round(float(v), 3) for v in (kept.mean(axis=0) if len(kept) else np.zeros(n))]
    return {**asdict(spec), "key": spec.key, "magnitude": cfg.magnitude, "r0_m": bench.cfg.atmosphere.r0_m,
            "strehl_long": s["strehl_long"], "strehl_short": s["strehl_short_median"],
            "residual_nm": s["resid_rms_nm_median"], "open_loop_nm": s["open_loop_rms_nm_median"],
            "diverged": s["diverged"], "closes": s["closes"], "frames": cfg.frames, "settle": cfg.settle, **extra}


def og_zeropoint(bench: Any, modulated: bool, reconstruct: Any, n: int, offset: np.ndarray, spec: RunSpec,
                 cfg: RobustnessConfig) -> tuple[np.ndarray, dict[str, Any]]:
    """The zeropoint ``g offset`` with g measured at the working point it reaches (``cfg.og_iterations``
    estimates: the first at the nominal working point, each next one with the previous scaled zeropoint), and
    what to record. A loop that diverges before giving a map keeps the last zeropoint (the plain one at first)."""
    from rtc.offline.optical_gain import estimate, working_point_maps

    zp, og, history = None, None, []
    rng = np.random.default_rng([spec.seed, NCPA_SEED, 1])
    for _ in range(cfg.og_iterations):
        maps = working_point_maps(bench, modulated, reconstruct, n, gain=spec.gain, leak=cfg.leak, zeropoint=zp,
                                  n_maps=cfg.og_maps)
        if not len(maps) or not np.all(np.isfinite(maps)):
            break
        og = estimate(bench, modulated, reconstruct, n, maps, eps_nm=cfg.og_eps_nm, noisy=cfg.og_noisy, rng=rng)
        zp = (og.clipped() * offset).astype(np.float32)
        history.append(round(float(np.mean(og.gains)), 4))
    if og is None:
        return offset, {"og_failed": True, "og_history": history}
    return zp, {**og.summary(), "og_history": history, "og_gains": [round(float(g), 3) for g in og.gains]}


def og_tracker(bench: Any, n: int, offset: np.ndarray, cfg: RobustnessConfig) -> Any:
    """The dither tracker of a run: ``cfg``'s probes on the bench's loop timing, starting from the plain zeropoint."""
    from rtc.offline.og_tracking import DitherTracker, TrackingConfig

    t = bench.cfg.timing
    tcfg = TrackingConfig(probes=cfg.track_probes, amplitude_nm=cfg.track_amplitude_nm, window=cfg.track_window)
    return DitherTracker(n, offset, tcfg, delay_frames=t.loop_delay_frames, substeps=t.substeps)


def sweep(cfg: RobustnessConfig, out: str | Path, *, workers: int = 2, progress: bool = True,
          backend: Backend | None = None) -> list[dict]:
    """Run every missing case of ``cfg`` (on ``backend``, default ``workers`` local processes:
    :func:`rtc.offline.runs.run_missing`); returns one record per (system, kind, value, seed), best gain chosen."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "robustness_config.json").write_text(json.dumps(asdict(cfg), indent=1))
    backend = backend or Backend(workers=workers)
    return choose(cfg, run_missing(_specs(cfg), run_one, cfg, out, f"robustness ({backend.describe()})",
                                   progress=progress, backend=backend))


def choose(cfg: RobustnessConfig, runs: dict[str, dict]) -> list[dict]:
    """One record per (system, kind, value, seed): the gain with the best long exposure (zero values share the
    nominal run, listed under every kind)."""
    rows = []
    for system in cfg.systems:
        for kind, (unit, _) in KINDS.items():
            for value in getattr(cfg, kind):
                for seed in cfg.seeds:
                    for og, track in _og_variants(cfg, kind):
                        cands = [runs[RunSpec(system, *_run_kind(kind, value), seed, g, og and value != 0,
                                              track and value != 0).key]
                                 for g in cfg.gains_for(system)]
                        best = _offset_reached(dict(max(cands, key=lambda r: r["strehl_long"])), runs, seed)
                        if cfg.og_compensation:
                            best["og_compensation"] = og
                        if cfg.og_tracking:
                            best["og_tracking"] = track
                        rows.append({**best, "kind": kind, "value": float(value), "unit": unit})
    return rows


def _offset_reached(best: dict, runs: dict[str, dict], seed: int) -> dict:
    """Replace the run's mean WFS-path modes by how far it went to its offset (runs before ``og_compensation``
    stored the offset as ``zeropoint``)."""
    offset = best.pop("offset", None) or best.pop("zeropoint", None)
    if offset is not None:
        zp = np.array(offset)
        ref = runs[RunSpec(best["system"], "nominal", 0.0, seed, best["gain"]).key]["wfs_mean_modes"]
        moved = np.array(best["wfs_mean_modes"]) - np.array(ref)
        best["offset_reached"] = round(float(moved @ zp / (zp @ zp)), 3)
        best["offset_error_nm"] = round(float(np.linalg.norm(moved - zp)), 1)
    best.pop("wfs_mean_modes", None)
    return best


def _mean(rows: list[dict], key: str) -> float:
    return float(np.mean([r[key] for r in rows]))


def _groups(rows: list[dict]) -> dict[tuple, list[dict]]:
    g: dict[tuple, list[dict]] = {}
    for r in rows:
        g.setdefault((r["kind"], r["value"], r["system"], zeropoint_mode(r)), []).append(r)
    return g


def _og_range(rows: list[dict]) -> str:
    """The mean optical gains of compensated rows, as "0.55-0.72" (empty: none measured or tracked)."""
    g = [r["og_mean"] for r in rows if "og_mean" in r]
    return "" if not g else f"{min(g):.2f}" + (f"-{max(g):.2f}" if max(g) - min(g) >= 0.005 else "")


def table(rows: list[dict]) -> str:
    """Long-exposure Strehl and science-path residual (mean over seeds) per perturbation, one column per system;
    compensated NCPA rows (``x OG``: gains measured before closing; ``x OG tracked``: tracked during the run) add
    the mean optical gain used (tracked: at the end of the run)."""
    systems = list(dict.fromkeys(r["system"] for r in rows))
    groups = _groups(rows)
    og_any = any(zeropoint_mode(r) != "plain" for r in rows)
    w = 31 if og_any else 24
    lines = [f"{'perturbation':>24} | " + " | ".join(f"{s:>{w}}" for s in systems),
             "(long-exposure Strehl, science-path residual nm; * = does not close, div = diverged"
             + ("; x OG = NCPA zeropoint scaled by the optical gains g measured at the working point, x OG tracked "
                "= by the gains tracked during the run (dither); mean g)" if og_any else ")")]
    for kind, value, mode in dict.fromkeys((r["kind"], r["value"], zeropoint_mode(r)) for r in rows):
        if mode != "plain" and value == 0:
            continue     # the nominal run again (it is in the JSON and starts the figure's dashed line)
        cells = []
        for s in systems:
            sub = groups.get((kind, value, s, mode))
            if not sub:
                cells.append(f"{'-':>{w}}")
                continue
            mark = "div" if any(r["diverged"] for r in sub) else ("*" if not all(r["closes"] for r in sub) else "")
            res = _mean(sub, "residual_nm")
            g = _og_range(sub)
            cell = f"{_mean(sub, 'strehl_long'):.3f} {res:7.1f} nm {mark:<3}" + (f" g {g}" if g else "")
            cells.append(cell.rjust(w))
        name = f"{kind} {value:g} {KINDS[kind][0]}" + {"plain": "", "og": " x OG", "tracked": " x OG tracked"}[mode]
        lines.append(f"{name:>24} | " + " | ".join(cells))
    return "\n".join(lines)


def plot(rows: list[dict], path: str | Path, title: str) -> None:
    """PNG: long-exposure Strehl against each perturbation (one panel per kind), one line per system (dashed:
    the NCPA zeropoint scaled by the optical gains measured before closing; dotted: by the tracked ones)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # the colours and labels of the magnitude sweep's figure
    colours = {"cnn-unmod": "tab:blue", "linear-mod": "tab:red", "linear-unmod": "tab:green"}
    labels = {"cnn-unmod": "CNN + unmodulated", "linear-mod": "linear + modulated 3 λ/D",
              "linear-unmod": "linear + unmodulated"}
    kinds = [k for k in KINDS if any(r["kind"] == k for r in rows)]
    groups = _groups(rows)
    fig, axes = plt.subplots(1, len(kinds), figsize=(max(3.6 * len(kinds), 5.5), 4.2), squeeze=False)
    for ax, kind in zip(axes[0], kinds):
        for s, mode in dict.fromkeys((r["system"], zeropoint_mode(r)) for r in rows if r["kind"] == kind):
            vals = sorted({r["value"] for r in rows if r["kind"] == kind and r["system"] == s
                           and zeropoint_mode(r) == mode})
            sub = [groups[(kind, v, s, mode)] for v in vals]
            y = np.array([_mean(g, "strehl_long") for g in sub])
            e = np.array([np.std([r["strehl_long"] for r in g]) for g in sub])
            bad = np.array([not all(r["closes"] for r in g) for g in sub], bool)
            name = short = labels.get(s, s)
            if mode != "plain":
                g = _og_range([r for grp in sub for r in grp])
                what = ", zeropoint × optical gain" + (" tracked in the run" if mode == "tracked" else "")
                name += what + (f" (mean g {g})" if g else "")
                short += what
            marker, ls = {"plain": ("o", "-"), "og": ("s", "--"), "tracked": ("^", ":")}[mode]
            ax.errorbar(vals, y, yerr=e, color=colours.get(s, "k"), lw=1.3, marker=marker, ms=4,
                        capsize=3, ls=ls, label=name)
            if bad.any():
                ax.plot(np.array(vals)[bad], y[bad], marker, mfc="white", mec=colours.get(s, "k"),
                        ms=7, label=f"{short}: does not close")
        ax.set_xlabel(KINDS[kind][1])
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("long-exposure Strehl at 1.6 µm\n(mean ± std over seeds)")
    handles, names = [], []
    for ax in axes[0]:
        for h, n in zip(*ax.get_legend_handles_labels()):
            if n not in names:
                handles.append(h)
                names.append(n)
    order = sorted(range(len(names)), key=lambda i: ("does not close" in names[i], i))
    handles, names = [handles[i] for i in order], [names[i] for i in order]
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()    # before the legend, so the panels keep their width and the legend goes outside
    axes[0][-1].legend(handles, names, fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    fig.savefig(path, dpi=120, bbox_inches="tight")   # the legend sits outside the axes
    plt.close(fig)
