"""Closed-loop sweeps in simulated time: Strehl against guide-star magnitude, seeing and seed, per system.

Where it sits: behind ``rtc eval closed-loop`` (:mod:`rtc.cli.eval`). Each point runs the loop in this process in
lockstep with the simulator's timeline (:class:`sim_hw.timeline.Timeline`: exposures, sub-steps and the
1.5-frame delay of the config, so CPU speed does not matter) with the daemon's own pieces: the engine's
:class:`engines.Preprocessor`, the engine, :class:`rtc.daemon.controller.ModalController` (leaky integrator,
CACAO mfilt semantics) and the M2C of the bench. What differs from ``rtc demo`` is only the transport (no
streams, no processes), so hundreds of points fit in a sweep.

Systems: ``cnn-unmod`` (the CNN on the unmodulated pyramid), ``linear-mod`` (push-pull linear reconstructor on
the 3 lambda/D modulated pyramid) and ``linear-unmod``. Every system gets its loop gain optimised per point over
``gains`` (the long-exposure Strehl decides); the linear + modulated baseline also over ``high_order_factors``: a
per-mode gain factor on the modes above half the DM cut-off, the usual modal gain split of modulated-pyramid
systems, which also compensates the optical gain that the pyramid loses at high orders under residual
turbulence (a per-mode gain is exactly an optical-gain compensation of the integrator). A point "closes" when
its long-exposure Strehl beats open loop by ``close_factor`` and its residual stays below the open-loop rms.

Results are one JSON file per (system, magnitude, seeing, seed, gain, factor) run under ``out/runs/``, so an
interrupted sweep resumes where it stopped; ``summarise`` picks the best gain per point.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from conftree import bounds
from rtc.offline.runs import run_missing

__all__ = ["SYSTEMS", "SweepConfig", "RunSpec", "run_one", "sweep", "summarise", "table", "plot"]

SYSTEMS = {"cnn-unmod": ("cnn_fp32.onnx", False), "linear-mod": ("linear_mod.npz", True),
           "linear-unmod": ("linear_unmod.npz", False)}
"""system -> (model file suffix in the models directory, modulated pyramid?)."""


@dataclass(frozen=True)
class SweepConfig:
    """What ``rtc eval closed-loop`` runs."""

    sim: str = "small"
    systems: tuple[str, ...] = tuple(SYSTEMS)
    magnitudes: tuple[float, ...] = (4.0, 8.0, 10.0, 12.0, 14.0)
    seeing: tuple[tuple[float, float], ...] = ((0.16, 1.0),)
    """(r0 at 500 nm in m, wind-speed scale) pairs."""
    seeds: tuple[int, ...] = (1, 2)
    gains: tuple[float, ...] = (0.2, 0.35, 0.5, 0.7)
    high_order_factors: tuple[float, ...] = (1.0, 1.5)
    """Per-mode gain factor on the upper half of the modes, tried for the linear + modulated baseline only."""
    leak: float = field(default=0.01, metadata=bounds(0.0, 1.0))
    frames: int = field(default=2000, metadata=bounds(10))
    settle: int = field(default=500, metadata=bounds(0))
    """Frames before the long exposure starts."""
    close_factor: float = 1.5
    models_dir: str = ""
    """Folder with ``<sim>_cnn_fp32.onnx``, ``<sim>_linear_mod.npz``, ``<sim>_linear_unmod.npz`` (default: shipped)."""


@dataclass(frozen=True)
class RunSpec:
    system: str
    magnitude: float
    r0_m: float
    wind_scale: float
    seed: int
    gain: float
    ho_factor: float = 1.0

    @property
    def key(self) -> str:
        return (f"{self.system}_m{self.magnitude:g}_r{self.r0_m:g}_w{self.wind_scale:g}_s{self.seed}"
                f"_g{self.gain:g}_h{self.ho_factor:g}")


def _specs(cfg: SweepConfig) -> list[RunSpec]:
    out = []
    for system in cfg.systems:
        factors = cfg.high_order_factors if system == "linear-mod" else (1.0,)
        for mag in cfg.magnitudes:
            for r0, wind in cfg.seeing:
                for seed in cfg.seeds:
                    for gain in cfg.gains:
                        out += [RunSpec(system, mag, r0, wind, seed, gain, h) for h in factors]
    return out


def load_system(system: str, sim: str, models_dir: str = "") -> Any:
    """The engine of ``system`` for simulator config ``sim`` (shipped models unless ``models_dir``)."""
    from engines import load_engine
    from rtc.paths import MODELS_DIR

    suffix, _ = SYSTEMS[system]
    path = (Path(models_dir) if models_dir else MODELS_DIR) / f"{Path(sim).stem}_{suffix}"
    # fp32 pinned: a sweep must not depend on which file the loader finds faster on this machine today
    opts = {"threads": 1, "precision": "fp32"} if path.suffix == ".onnx" else {}
    return load_engine(path, provider="cpu", **opts)


def high_order_factors(n_modes: int, factor: float) -> np.ndarray | None:
    """Per-mode gain factors: ``factor`` on the upper half of the modes (None when 1)."""
    if factor == 1.0:
        return None
    f = np.ones(n_modes, np.float32)
    f[n_modes // 2:] = factor
    return f


def run_one(spec: RunSpec, cfg: SweepConfig) -> dict[str, Any]:
    """One closed-loop run; returns its Strehl (short median, long), residual rms and whether it closed."""
    from rtc.offline.loopsim import engine_reconstructor, simulate
    from sim_hw import build_bench, load_sim_config

    overrides = {"photons": {"magnitude": spec.magnitude},
                 "atmosphere": {"r0_m": spec.r0_m, "wind_scale": spec.wind_scale}}
    bench = build_bench(load_sim_config(cfg.sim, overrides), spec.seed)
    engine = load_system(spec.system, cfg.sim, cfg.models_dir)
    n = engine.n_modes
    res = simulate(bench, SYSTEMS[spec.system][1], engine_reconstructor(engine), n, gain=spec.gain, leak=cfg.leak,
                   gain_factors=high_order_factors(n, spec.ho_factor), frames=cfg.frames, settle=cfg.settle)
    return {**asdict(spec), "key": spec.key, **res.summary(), "frames": cfg.frames, "settle": cfg.settle}


def sweep(cfg: SweepConfig, out: str | Path, *, workers: int = 2, progress: bool = True) -> list[dict]:
    """Run every missing point of ``cfg`` (``workers`` processes); returns all run records."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "sweep_config.json").write_text(json.dumps(asdict(cfg), indent=1))
    specs = _specs(cfg)
    runs = run_missing(specs, run_one, cfg, out, "closed-loop sweep", workers=workers, progress=progress)
    return [runs[s.key] for s in specs]


def summarise(runs: list[dict]) -> list[dict]:
    """Best gain (and factor) per (system, magnitude, seeing) over seeds: mean and std of the Strehl over seeds."""
    groups: dict[tuple, dict[tuple, list[dict]]] = {}
    for r in runs:
        point = (r["system"], r["magnitude"], r["r0_m"], r["wind_scale"])
        groups.setdefault(point, {}).setdefault((r["gain"], r["ho_factor"]), []).append(r)
    rows = []
    for (system, mag, r0, wind), by_gain in sorted(groups.items()):
        def score(item):
            return float(np.mean([r["strehl_long"] for r in item[1]]))
        (gain, ho), best = max(by_gain.items(), key=score)
        le = np.array([r["strehl_long"] for r in best])
        se = np.array([r["strehl_short_median"] for r in best])
        rows.append({"system": system, "magnitude": mag, "r0_m": r0, "wind_scale": wind, "gain": gain,
                     "ho_factor": ho, "seeds": len(best), "strehl_long_mean": round(float(le.mean()), 4),
                     "strehl_long_std": round(float(le.std()), 4), "strehl_short_mean": round(float(se.mean()), 4),
                     "resid_rms_nm_mean": round(float(np.mean([r["resid_rms_nm_median"] for r in best])), 1),
                     "closes": all(r["closes"] for r in best)})
    return rows


def table(rows: list[dict]) -> str:
    """Long-exposure Strehl (mean +- std over seeds) per magnitude, one column per system, with the chosen gain."""
    systems = list(dict.fromkeys(r["system"] for r in rows))
    seeing = sorted({(r["r0_m"], r["wind_scale"]) for r in rows})
    lines = []
    for r0, wind in seeing:
        sub = [r for r in rows if (r["r0_m"], r["wind_scale"]) == (r0, wind)]
        mags = sorted({r["magnitude"] for r in sub})
        lines.append(f"long-exposure Strehl, r0 {r0:g} m at 500 nm, wind x{wind:g} (gain[, high-order factor]; "
                     "* = does not close)")
        lines.append(f"{'mag':>5} | " + " | ".join(f"{s:>26}" for s in systems))
        for m in mags:
            cells = []
            for s in systems:
                r = next((x for x in sub if x["system"] == s and x["magnitude"] == m), None)
                if r is None:
                    cells.append(f"{'-':>26}")
                    continue
                g = f"g {r['gain']:g}" + (f",{r['ho_factor']:g}" if r["ho_factor"] != 1.0 else "")
                mark = "" if r["closes"] else "*"
                cells.append(f"{r['strehl_long_mean']:.3f}+-{r['strehl_long_std']:.3f} {g:>9}{mark:1}".rjust(26))
            lines.append(f"{m:5g} | " + " | ".join(cells))
        lines.append("")
    return "\n".join(lines)


def plot(rows: list[dict], path: str | Path, title: str) -> None:
    """PNG: long-exposure Strehl against magnitude, error bars over seeds, open markers where a loop fails."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seeing = sorted({(r["r0_m"], r["wind_scale"]) for r in rows})
    fig, axes = plt.subplots(1, len(seeing), figsize=(6.5 * len(seeing) + 2.5, 4.5), squeeze=False)
    colours = {"cnn-unmod": "tab:blue", "linear-mod": "tab:red", "linear-unmod": "tab:green"}
    labels = {"cnn-unmod": "CNN + unmodulated", "linear-mod": "linear + modulated 3 λ/D",
              "linear-unmod": "linear + unmodulated"}
    for ax, (r0, wind) in zip(axes[0], seeing):
        for system in dict.fromkeys(r["system"] for r in rows):
            sub = sorted((r for r in rows if r["system"] == system and (r["r0_m"], r["wind_scale"]) == (r0, wind)),
                         key=lambda r: r["magnitude"])
            m = np.array([r["magnitude"] for r in sub])
            s = np.array([r["strehl_long_mean"] for r in sub])
            e = np.array([r["strehl_long_std"] for r in sub])
            ok = np.array([r["closes"] for r in sub], bool)
            c = colours.get(system, "k")
            ax.errorbar(m, s, yerr=e, color=c, lw=1.2, capsize=3, label=labels.get(system, system))
            if (~ok).any():
                ax.plot(m[~ok], s[~ok], "o", mfc="white", mec=c, ms=7, label=f"{labels.get(system, system)}: "
                        "does not close")
        ax.set_xlabel("guide-star magnitude")
        ax.set_ylabel("long-exposure Strehl at 1.6 µm")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.set_title(f"r0 {r0:g} m (500 nm), wind ×{wind:g}", fontsize=9)
    axes[0][-1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
