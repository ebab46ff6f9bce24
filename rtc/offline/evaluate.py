"""Open-loop dynamic-range evaluation: relative reconstruction error against input rms, per engine and magnitude.

Where it sits: behind ``rtc eval dynamic-range`` (:mod:`rtc.cli.eval`). For each input rms (log spaced, nm) it
draws power-law wavefronts in the controlled modal space (:mod:`rtc.offline.screens`), senses them with the
simulator's unmodulated or modulated pyramid at a few guide-star magnitudes (NaN = noiseless), preprocesses them
with the constants inside each engine's metadata (as the daemon does) and reconstructs. The metric is
``||a_hat - a|| / ||a||``: the residual-to-input wavefront rms, since the modes are orthonormal.

The same wavefronts and the same noise seeds are used for every case, so cases differ only by sensor and engine.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from conftree import bounds
from rtc.offline.errors import DatagenError
from rtc.offline.progress import Progress
from rtc.offline.screens import out_of_band_residual, power_law_coefficients

__all__ = ["KOLMOGOROV", "DynamicRangeConfig", "EvalCase", "dynamic_range", "noise_propagation", "plot_dynamic_range",
           "summary_table"]

KOLMOGOROV = -11.0 / 3.0
"""PSD index of Kolmogorov turbulence (phase PSD ~ k^-11/3)."""

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DynamicRangeConfig:
    """What ``rtc eval dynamic-range`` measures."""

    rms_min_nm: float = field(default=5.0, metadata=bounds(0.0, lo_open=True))
    rms_max_nm: float = field(default=600.0, metadata=bounds(0.0, lo_open=True))
    n_rms: int = field(default=12, metadata=bounds(2, 200))
    """Number of log-spaced input rms values."""
    magnitudes: tuple[float, ...] = (5.0, 8.0, 11.0)
    """Guide-star magnitudes with camera noise."""
    noiseless: bool = True
    """Also evaluate without noise (reported as magnitude None)."""
    n_draws: int = field(default=12, metadata=bounds(1, 10000))
    """Wavefronts per rms value (the same for every case and magnitude)."""
    psd_index: float = -2.0
    """PSD index of the test wavefronts (-2: middle of the training range; Kolmogorov: -11/3, :data:`KOLMOGOROV`)."""
    out_of_band_fraction: float = field(default=0.0, metadata=bounds(0.0, 10.0))
    """rms of an out-of-band wavefront (orthogonal to every controlled mode) added to each draw, as a fraction of
    its in-band rms: the closed-loop residual has one (the DM's fitting error) and the sensor sees it (aliasing).
    The metric stays the in-band error."""
    seed: int = field(default=1234, metadata=bounds(0))
    """Draws use SeedSequence([seed, i_rms, j]); noise adds the magnitude index."""

    def rms_values(self) -> np.ndarray:
        """The log-spaced input rms values, nm."""
        return np.geomspace(self.rms_min_nm, self.rms_max_nm, self.n_rms)


@dataclass
class EvalCase:
    """One sensor + engine pair to evaluate."""

    name: str
    """e.g. ``unmod+cnn``."""
    engine: Any
    """An ``engines.Engine``."""
    modulated: bool
    """Which pyramid feeds it."""
    source: str = ""
    """Where the engine came from (file path)."""


def _engine_batch(engine: Any, x: np.ndarray) -> np.ndarray:
    run_batch = getattr(engine, "run_batch", None)
    if run_batch is not None:
        return np.asarray(run_batch(x))
    out = np.empty((len(x), engine.n_modes), np.float32)
    for k in range(len(x)):
        engine.run(x[k], out=out[k])
    return out


def dynamic_range(
    bench: Any, cases: list[EvalCase], cfg: DynamicRangeConfig, *, progress: bool = True
) -> dict[str, Any]:
    """Run the evaluation.

    Parameters
    ----------
    bench : sim_hw.SimBench
    cases : list of EvalCase
    cfg : DynamicRangeConfig
    progress : bool

    Returns
    -------
    dict
        ``rms_nm`` (list), ``magnitudes`` (list, None = noiseless), ``cases``: one entry per case x magnitude
        with ``case``, ``sensor``, ``magnitude``, ``rel_error_median``, ``rel_error_mean``, ``rel_error_p90``
        (lists over rms), plus the config.

    Raises
    ------
    DatagenError
        An engine's mode count or input shape does not match the bench.
    """
    from engines.preprocess import Preprocessor
    from rtc.offline.datagen import SampleDrawer
    from rtc.offline.sensing import SimSensor

    sensors = {m: SimSensor(bench, m) for m in {c.modulated for c in cases}}
    drawer = SampleDrawer(next(iter(sensors.values())))
    n_modes = drawer.sensor.n_modes
    for c in cases:
        if c.engine.n_modes != n_modes or tuple(c.engine.input_shape) != drawer.sensor.input_shape:
            raise DatagenError(f"{c.name} ({c.source}): engine {tuple(c.engine.input_shape)} -> {c.engine.n_modes} "
                               f"does not match the bench {drawer.sensor.input_shape} -> {n_modes}")
    pres = {}
    for c in cases:
        params = getattr(c.engine.metadata, "preprocess", None)
        pres[c.name] = Preprocessor(params) if params is not None else sensors[c.modulated].preprocessor
    rms_values = cfg.rms_values()
    mags = ([math.nan] if cfg.noiseless else []) + [float(m) for m in cfg.magnitudes]
    err = np.empty((len(cases), len(mags), len(rms_values), cfg.n_draws))
    bar = Progress(len(rms_values) * len(mags) * len(sensors) * cfg.n_draws, "dynamic range", "frames",
                   enabled=progress)
    x = np.empty((cfg.n_draws, *drawer.sensor.input_shape), np.float32)
    for i, rms in enumerate(rms_values):
        a = np.stack([
            power_law_coefficients(np.random.default_rng([cfg.seed, i, j]), drawer.freqs_cpp, np.array([rms]),
                                   np.array([cfg.psd_index]))[0] for j in range(cfg.n_draws)
        ]).astype(np.float32)
        extra = [None] * cfg.n_draws
        if cfg.out_of_band_fraction > 0:  # the same out-of-band wavefront for every sensor and magnitude
            extra = [out_of_band_residual(np.random.default_rng([cfg.seed, i, j, 0]), drawer.sensor.phase,
                                          drawer.pupil, cfg.out_of_band_fraction * rms) for j in range(cfg.n_draws)]
        for im, mag in enumerate(mags):
            for modulated, sensor in sensors.items():
                raws = [sensor.raw_frame(a[j], mag, np.random.default_rng([cfg.seed, i, j, im + 1]), extra[j])
                        for j in range(cfg.n_draws)]
                bar.update(cfg.n_draws)
                for ic, c in enumerate(cases):
                    if c.modulated != modulated:
                        continue
                    for j, raw in enumerate(raws):
                        pres[c.name].run(raw, out=x[j])
                    est = _engine_batch(c.engine, x)
                    err[ic, im, i] = np.linalg.norm(est - a, axis=1) / np.linalg.norm(a, axis=1)
    bar.close()
    results = []
    for ic, c in enumerate(cases):
        for im, mag in enumerate(mags):
            e = err[ic, im]
            results.append({
                "case": c.name,
                "sensor": "modulated" if c.modulated else "unmodulated",
                "engine": c.source,
                "precision_executed": getattr(c.engine, "precision_executed", ""),
                "magnitude": None if math.isnan(mag) else float(mag),
                "rel_error_median": np.median(e, axis=1).round(5).tolist(),
                "rel_error_mean": e.mean(axis=1).round(5).tolist(),
                "rel_error_p90": np.percentile(e, 90, axis=1).round(5).tolist(),
            })
    return {
        "metric": "||a_hat - a|| / ||a|| (residual / input wavefront rms; orthonormal modes)",
        "rms_nm": rms_values.round(3).tolist(),
        "magnitudes": [None if math.isnan(m) else float(m) for m in mags],
        "psd_index": cfg.psd_index,
        "out_of_band_fraction": cfg.out_of_band_fraction,
        "n_draws": cfg.n_draws,
        "seed": cfg.seed,
        "n_modes": n_modes,
        "cases": results,
    }


def summary_table(result: dict[str, Any], magnitude: float | None = None) -> str:
    """A readable table of the median relative error: one row per rms, one column per case (one magnitude)."""
    rows = [r for r in result["cases"] if r["magnitude"] == magnitude]
    label = "noiseless" if magnitude is None else f"mag {magnitude:g}"
    head = f"{'rms nm':>8} | " + " | ".join(f"{r['case']:>14}" for r in rows)
    lines = [f"median relative error ({label})", head, "-" * len(head)]
    for i, rms in enumerate(result["rms_nm"]):
        lines.append(f"{rms:8.1f} | " + " | ".join(f"{r['rel_error_median'][i]:14.3f}" for r in rows))
    return "\n".join(lines)


def plot_dynamic_range(result: dict[str, Any], path: Any) -> None:
    """PNG: median relative error vs input rms; line style per case, colour per magnitude (matplotlib here only)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    styles = ["-", "--", ":", "-."]
    names = list(dict.fromkeys(r["case"] for r in result["cases"]))
    mags = result["magnitudes"]
    palette = ["tab:blue", "tab:orange", "tab:red", "tab:purple", "tab:brown", "tab:olive"]
    fig, ax = plt.subplots(figsize=(10, 5))
    for r in result["cases"]:
        im = mags.index(r["magnitude"])
        colour = "black" if r["magnitude"] is None else palette[(im - (None in mags)) % len(palette)]
        label = f"{r['case']}, {'noiseless' if r['magnitude'] is None else 'mag %g' % r['magnitude']}"
        ax.plot(result["rms_nm"], r["rel_error_median"], styles[names.index(r["case"]) % 4], color=colour,
                marker="o", ms=3, label=label)
    ax.axhline(0.25, color="grey", lw=0.8, label="0.25 (design goal)")
    ax.axhline(0.4, color="grey", lw=0.8, ls="--", label="0.4")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("input wavefront rms (nm)")
    ax.set_ylabel("residual rms / input rms (median)")
    spectrum = ("Kolmogorov" if abs(result["psd_index"] - KOLMOGOROV) < 1e-6 else f"PSD index {result['psd_index']:.2g}")
    oob = result.get("out_of_band_fraction", 0.0)
    ax.set_title(f"Open-loop dynamic range: {result['n_modes']} modes, {spectrum}"
                 + (f", out-of-band {oob:g} x in-band" if oob else "") + f", {result['n_draws']} draws, "
                 f"seed {result['seed']}", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)  # outside: hides nothing
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def noise_propagation(bench: Any, cases: list[EvalCase], *, rms_nm: tuple[float, ...] = (0.0, 20.0, 50.0, 100.0),
                      magnitude: float = 11.0, n_draws: int = 6, n_noise: int = 8, psd_index: float = -2.0,
                      seed: int = 4321, probe_nm: float = 20.0, progress: bool = True) -> dict[str, Any]:
    """Noise in the reconstruction (nm rms) at each working point: the residual the loop sits on (``rms_nm``).

    For each draw the engine's noiseless estimate is the reference; ``n_noise`` camera-noise realisations at
    ``magnitude`` give the spread ``sqrt(mean ||a_noisy - a_noiseless||^2)``. A linear reconstructor propagates
    the same noise at every working point; a CNN's gain, hence its noise, can change with the residual.

    The **response** is the reconstructor's small-signal gain there: a push-pull probe ``±d`` (random modes,
    ``probe_nm`` rms) on top of the working point, ``(a(x+d) - a(x-d)) . d / (2 |d|^2)``, noiseless
    (``response``) and averaged over the ``n_noise`` noisy exposures, each pair of frames drawn with the same camera
    seed (``response_noisy``: a nonlinear estimator can pass a clean probe and still shrink a noisy frame, which
    it can tell from the frame itself). An estimator that damps its output has less noise *and* less response;
    the loop gain makes up the response, so the noise the loop feels is ``noise / response_noisy``
    (``noise_referred_nm``): that is the fair comparison.
    """
    from engines.preprocess import Preprocessor
    from rtc.offline.datagen import SampleDrawer
    from rtc.offline.sensing import SimSensor

    sensors = {m: SimSensor(bench, m) for m in {c.modulated for c in cases}}
    drawer = SampleDrawer(next(iter(sensors.values())))
    pres = {c.name: Preprocessor(c.engine.metadata.preprocess) for c in cases}
    x = np.empty((3 * n_noise + 3, *drawer.sensor.input_shape), np.float32)
    noise = np.zeros((len(cases), len(rms_nm)))
    response = np.zeros((len(cases), len(rms_nm)))
    response_noisy = np.zeros((len(cases), len(rms_nm)))
    bar = Progress(len(rms_nm) * n_draws * len(sensors), "noise propagation", "draws", enabled=progress)
    for i, rms in enumerate(rms_nm):
        for j in range(n_draws):
            rng = np.random.default_rng([seed, i, j])
            a = (power_law_coefficients(rng, drawer.freqs_cpp, np.array([max(rms, 1e-3)]),
                                        np.array([psd_index]))[0] * (rms > 0)).astype(np.float32)
            d = np.random.default_rng([seed, i, j, 0x50]).standard_normal(a.size)
            d = (d * probe_nm / np.sqrt(np.mean(d**2) * a.size)).astype(np.float32)  # |d| = probe_nm (orthonormal)
            for modulated, sensor in sensors.items():
                raws = [sensor.raw_frame(a, math.nan, rng)]
                raws += [sensor.raw_frame(a, magnitude, np.random.default_rng([seed, i, j, k + 1]))
                         for k in range(n_noise)]
                raws += [sensor.raw_frame(a + d, math.nan, rng), sensor.raw_frame(a - d, math.nan, rng)]
                for k in range(n_noise):  # the probe on noisy frames, +d and -d with the same camera seed
                    raws += [sensor.raw_frame(a + sign * d, magnitude, np.random.default_rng([seed, i, j, k + 1]))
                             for sign in (1, -1)]
                bar.update(1)
                for ic, c in enumerate(cases):
                    if c.modulated != modulated:
                        continue
                    for k, raw in enumerate(raws):
                        pres[c.name].run(raw, out=x[k])
                    est = _engine_batch(c.engine, x).astype(np.float64)
                    noisy = est[1:n_noise + 1]
                    noise[ic, i] += np.mean(np.sum((noisy - est[0]) ** 2, axis=1)) / n_draws
                    plus, minus = est[n_noise + 1], est[n_noise + 2]
                    response[ic, i] += float((plus - minus) @ d) / (2 * float(d @ d)) / n_draws
                    pairs = est[n_noise + 3:].reshape(n_noise, 2, -1)
                    response_noisy[ic, i] += float(np.mean((pairs[:, 0] - pairs[:, 1]) @ d)) / (2 * float(d @ d)) \
                        / n_draws
    bar.close()
    rows = [{"case": c.name, "sensor": "modulated" if c.modulated else "unmodulated",
             "noise_nm": np.sqrt(noise[ic]).round(2).tolist(), "response": response[ic].round(4).tolist(),
             "response_noisy": response_noisy[ic].round(4).tolist(),
             "noise_referred_nm": (np.sqrt(noise[ic]) / np.maximum(response_noisy[ic], 1e-6)).round(2).tolist()}
            for ic, c in enumerate(cases)]
    return {"metric": "sqrt(mean ||a_noisy - a_noiseless||^2), nm; response(_noisy): small-signal gain on "
            "noiseless (noisy) frames; referred: noise / response_noisy", "working_point_rms_nm": list(rms_nm),
            "magnitude": magnitude, "n_draws": n_draws, "n_noise": n_noise, "psd_index": psd_index, "seed": seed,
            "probe_nm": probe_nm, "cases": rows}
