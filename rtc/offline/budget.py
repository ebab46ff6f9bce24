"""Error budget and transfer functions of a closed loop, from runs on the same turbulence.

Where it sits: behind ``rtc eval budget`` (:mod:`rtc.cli.eval`), on :func:`rtc.offline.loopsim.simulate`. For one
system (engine + sensor) at one magnitude and seed, three runs see the same turbulence:

- ``oracle``: a perfect noiseless linear sensor (the true controlled-mode coefficients) at the system's gain: its
  in-band residual is the **servo-lag** (temporal) error alone;
- ``noiseless``: the system with a noiseless camera: adds **aliasing and reconstruction** error (the sensor's
  response to out-of-band wavefront and its nonlinearity) to the servo-lag;
- ``noisy``: the system at the magnitude: adds **noise**.

The **fitting** error is the open-loop turbulence outside the controlled modes (no DM command can reach it). Terms
are mean-square differences (nm rms): aliasing = sqrt(<noiseless^2> - <oracle^2>), noise =
sqrt(<noisy^2> - <noiseless^2>); total = sqrt(<noisy in-band^2> + fitting^2).

Transfer functions from the telemetry: rejection ``|RTF(f)| = sqrt(PSD(residual) / PSD(open loop))`` per mode group,
from the noiseless run (the system) and the oracle run (the control law alone: it checks the delay model); noise
``|NTF(f)| = sqrt(PSD(noisy - noiseless residual) / PSD(noise))``, the noise being the difference of the two runs'
measurement errors (modeval minus the true residual coefficients; their aliasing parts cancel). Theory: the discrete
integrator with the delay of the bench (command of frame k applied from the start of exposure k + 2 at 1.5
frames), ``RTF = 1 / (1 + g z^-d / (1 - (1 - leak) z^-1))``, ``NTF = RTF * g z^-d / (1 - (1 - leak) z^-1)``.

:func:`run_budget` runs :func:`error_budget` for several systems at their working points (the best gain, modal
factors and frame rate of a ``rtc eval closed-loop`` sweep when given one) and returns the report of
``rtc eval budget``: the table of terms, ``budget.json`` and the transfer-function figure.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from rtc.offline.eval_report import (
    EvalReport,
    Figure,
    check_arguments,
    rates_text,
    split_systems,
)

__all__ = ["error_budget", "theory_rtf", "measured_tf", "plot_transfer_functions", "bench_overrides",
           "gains_from_sweep", "budget_table", "run_budget"]

N_GROUPS = 3
"""Mode groups of the transfer-function plot: low, middle and high thirds of the controlled modes."""
SEGMENT = 256
"""Frames per Welch segment of the PSDs (1/8 s at 2 kHz: resolution 7.8 Hz)."""
TERMS = ("fitting_nm", "servo_lag_nm", "aliasing_reconstruction_nm", "noise_nm", "total_nm", "measured_total_nm",
         "strehl_long")
"""The rows of the budget table, in order."""
ARRAYS = ("rtf", "rtf_oracle", "ntf", "theory")
"""The transfer-function entries of :func:`error_budget`'s result: in the figure, not in ``budget.json``."""


def _ms(values: list[float]) -> float:
    return float(np.mean(np.square(values))) if values else math.nan


def theory_rtf(f_hz: np.ndarray, frame_rate_hz: float, gain: float, leak: float, delay_frames: float) -> dict:
    """``|RTF|`` and ``|NTF|`` of the leaky integrator with ``d = ceil(delay - 1/2) + 1`` frames of pure delay."""
    d = int(math.ceil(delay_frames - 0.5)) + 1
    z = np.exp(2j * np.pi * np.asarray(f_hz) / frame_rate_hz)
    ol = gain * z ** (-d) / (1 - (1 - leak) / z)
    rtf = 1 / (1 + ol)
    return {"rtf": np.abs(rtf), "ntf": np.abs(rtf * ol), "delay_frames_discrete": d}


def _psd(x: np.ndarray) -> np.ndarray:
    """Welch PSD (arbitrary units) along axis 0, averaged over segments; (n_freq, n_modes)."""
    n = (len(x) // SEGMENT) * SEGMENT
    if n == 0:
        raise ValueError(f"need at least {SEGMENT} recorded frames for the PSDs")
    seg = x[:n].reshape(-1, SEGMENT, x.shape[1])
    seg = seg - seg.mean(axis=1, keepdims=True)
    w = np.hanning(SEGMENT)[None, :, None]
    return (np.abs(np.fft.rfft(seg * w, axis=1)) ** 2).mean(axis=0)


def measured_tf(num: np.ndarray, den: np.ndarray, frame_rate_hz: float) -> dict:
    """sqrt(PSD(num) / PSD(den)) per mode group, from (frames, n_modes) series."""
    pn, pd = _psd(num), _psd(den)
    f = np.fft.rfftfreq(SEGMENT, 1.0 / frame_rate_hz)
    groups = np.array_split(np.arange(num.shape[1]), N_GROUPS)
    return {"f_hz": f, "groups": [(int(g[0]), int(g[-1])) for g in groups],
            "tf": [np.sqrt(pn[:, g].sum(axis=1) / np.maximum(pd[:, g].sum(axis=1), 1e-30)) for g in groups]}


def error_budget(bench_factory, system_engine: Any, modulated: bool, *, gain: float, leak: float = 0.01,
                 frames: int = 3000, settle: int = 500, gain_factors: np.ndarray | None = None,
                 predict_at: int | None = None) -> dict[str, Any]:
    """The four terms and the transfer functions of one system (see the module docstring).

    ``bench_factory(noiseless: bool)`` builds the bench (same seed and turbulence each call). ``predict_at``:
    every run with the daemon's predictive control fitted at that frame on its own pseudo-open loop (the
    oracle's: the true disturbance), so the servo-lag term is the predictor's.
    """
    from rtc.offline.loopsim import engine_reconstructor, oracle_reconstructor, simulate

    n = system_engine.n_modes
    kw = dict(gain=gain, leak=leak, gain_factors=gain_factors, frames=frames, settle=settle, record=True,
              predict_at=predict_at)
    b_oracle = bench_factory(True)
    oracle = simulate(b_oracle, modulated, oracle_reconstructor(b_oracle, n), n, **kw)
    clean = simulate(bench_factory(True), modulated, engine_reconstructor(system_engine), n, **kw)
    noisy_bench = bench_factory(False)
    noisy = simulate(noisy_bench, modulated, engine_reconstructor(system_engine), n, **kw)
    if noisy.diverged or clean.diverged:
        return {"diverged": True, "gain": gain}
    fitting = math.sqrt(_ms(noisy.oob_rms_nm))
    servo = math.sqrt(_ms(oracle.inband_rms_nm))
    alias = math.sqrt(max(_ms(clean.inband_rms_nm) - _ms(oracle.inband_rms_nm), 0.0))
    noise = math.sqrt(max(_ms(noisy.inband_rms_nm) - _ms(clean.inband_rms_nm), 0.0))
    total = math.sqrt(_ms(noisy.inband_rms_nm) + fitting**2)
    rate = noisy_bench.cfg.timing.frame_rate_hz
    rtf = measured_tf(clean.resid_modes, clean.open_modes, rate)
    rtf_oracle = measured_tf(oracle.resid_modes, oracle.open_modes, rate)
    # the noise the loop saw: the difference of the two runs' measurement errors (their aliasing, driven by the
    # same turbulence, cancels); what it did: the difference of their residuals
    err_noisy = noisy.meas_modes - noisy.resid_modes
    err_clean = clean.meas_modes - clean.resid_modes
    ntf = measured_tf(noisy.resid_modes - clean.resid_modes, err_noisy - err_clean, rate)
    theory = theory_rtf(rtf["f_hz"], rate, gain, leak, noisy_bench.cfg.timing.loop_delay_frames)
    return {"diverged": False, "gain": gain, "fitting_nm": round(fitting, 1), "servo_lag_nm": round(servo, 1),
            "aliasing_reconstruction_nm": round(alias, 1), "noise_nm": round(noise, 1),
            "total_nm": round(total, 1), "measured_total_nm": round(math.sqrt(_ms(noisy.resid_rms_nm)), 1),
            "strehl_long": round(noisy.strehl_long, 4), "rtf": rtf, "rtf_oracle": rtf_oracle, "ntf": ntf,
            "theory": theory, **({} if predict_at is None else {
                "predictor_driven_oracle": oracle.predictor["driven"], "predictor_driven": noisy.predictor["driven"],
                "predict_at": predict_at})}


def plot_transfer_functions(results: dict[str, dict], path: str | Path, title: str) -> None:
    """PNG: measured rejection and noise transfer functions per mode group against the integrator theory."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = {k: v for k, v in results.items() if not v.get("diverged")}
    fig, axes = plt.subplots(len(ok), 2, figsize=(12, 3.6 * max(len(ok), 1)), squeeze=False)
    for row, (name, r) in zip(axes, ok.items()):
        for ax, key, label in ((row[0], "rtf", "rejection |RTF|"), (row[1], "ntf", "noise |NTF|")):
            m = r[key]
            colours = ("tab:blue", "tab:orange", "tab:green")
            for (lo, hi), tf, c in zip(m["groups"], m["tf"], colours):
                ax.loglog(m["f_hz"][1:], tf[1:], color=c, lw=1, label=f"{name}, modes {lo}-{hi}")
            if key == "rtf":
                o = r["rtf_oracle"]
                ax.loglog(o["f_hz"][1:], np.mean(o["tf"], axis=0)[1:], color="0.4", lw=1, ls=":",
                          label="oracle sensor (control law alone), all modes")
            ax.loglog(m["f_hz"][1:], r["theory"][key][1:], "k--", lw=1.2,
                      label=f"integrator g={r['gain']:g}, {r['theory']['delay_frames_discrete']}-frame delay"
                      + (" (theory without the predictor)" if r.get("predict_at") is not None else ""))
            ax.set_xlabel("temporal frequency (Hz)")
            ax.set_ylabel(label)
            ax.set_title(f"{name}: {label}", fontsize=9)
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=7, loc="lower right" if key == "rtf" else "lower left")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def bench_overrides(magnitude: float, noiseless: bool, frame_rate_hz: float = 0.0) -> dict:
    """sim_hw config overrides of one budget run: the star's magnitude, a noiseless camera for the oracle and
    noiseless runs, and the frame rate when not the config's (0)."""
    over: dict = {"photons": {"magnitude": magnitude}}
    if noiseless:
        over["camera"] = {"model": "noiseless"}
    if frame_rate_hz:
        over["timing"] = {"frame_rate_hz": frame_rate_hz}
    return over


def gains_from_sweep(rows: Iterable[dict], magnitude: float) -> dict[str, tuple[float, float, float, float]]:
    """system -> (gain, high-order factor, fraction of modes controlled, frame rate Hz, 0: the config's) chosen
    at ``magnitude`` by ``rtc eval closed-loop`` (its ``closed_loop.json`` rows; rows of sweeps that did not
    vary the controlled fraction or the rate read as 1 and 0)."""
    return {r["system"]: (r["gain"], r["ho_factor"], r.get("controlled", 1.0), r.get("frame_rate_hz", 0.0))
            for r in rows if r["magnitude"] == magnitude}


def budget_table(results: dict[str, dict]) -> str:
    """One row per term of :data:`TERMS`, one column per system (``diverged`` where its loop diverged)."""
    w = max([16] + [len(s) + 2 for s in results])
    lines = [f"{'term':<28}" + "".join(f"{s:>{w}}" for s in results)]
    for k in TERMS:
        lines.append(f"{k:<28}" + "".join(f"{r.get(k, 'diverged')!s:>{w}}" for r in results.values()))
    return "\n".join(lines)


def run_budget(sim: str, out: str | Path, *, systems: str | Iterable[str] = "cnn-unmod,linear-mod",
               magnitude: float = 8.0, seed: int = 1, gain: float = 0.4, gains_from: str | Path | None = None,
               frames: int = 3000, settle: int = 500, models: str = "", progress: bool = True,
               predictor: bool = False, wind_m_s: float = 0.0) -> EvalReport:
    """The error budget of each system at ``magnitude`` (three runs each, same seed), at the working point
    ``gains_from`` (a ``closed_loop.json``, :func:`gains_from_sweep`) chose for it, else at ``gain`` with every
    mode controlled at the config's rate: the table, ``OUT/budget.json`` (without the transfer functions) and
    ``OUT/transfer_functions.png``. ``progress``: one line per system on stderr. ``predictor``: each system
    also with the daemon's predictive control, fitted at frame ``settle - 100`` on the frames before (a column
    ``<system> + predictor``). ``wind_m_s``: every layer at this speed (0: the config's profile)."""
    from rtc.offline.closed_loop import SYSTEMS, load_system, modal_gain_factors
    from sim_hw import build_bench, load_sim_config

    names = tuple(dict.fromkeys(split_systems(systems)))  # each system once
    if any(s not in SYSTEMS for s in names) or frames - settle < 256:
        check_arguments(["--systems from cnn-unmod, linear-mod, linear-unmod; --frames - --settle >= 256"])
    chosen = gains_from_sweep(json.loads(Path(gains_from).read_text()), magnitude) if gains_from else {}

    if predictor and settle - 100 < 200:
        check_arguments(["--predictor fits on the frames before --settle - 100: give --settle >= 300"])

    n_layers = len(load_sim_config(sim).atmosphere.wind_speeds_m_s)

    def bench_factory(rate: float):
        def factory(noiseless: bool):
            over = bench_overrides(magnitude, noiseless, rate)
            if wind_m_s:
                over.setdefault("atmosphere", {})["wind_speeds_m_s"] = [float(wind_m_s)] * n_layers
            return build_bench(load_sim_config(sim, over), seed)
        return factory

    results = {}
    for s in names:
        g, ho, cut, rate = chosen.get(s, (gain, 1.0, 1.0, 0.0))
        engine = load_system(s, sim, models)
        if progress:
            print(f"- {s}: gain {g:g}, high-order factor {ho:g}, modes controlled {cut:g}"
                  + (f", {rate:g} Hz" if rate else "") + f" (3 runs of {frames} frames)", file=sys.stderr)
        for label, at in [(s, None)] + ([(f"{s} + predictor", settle - 100)] if predictor else []):
            results[label] = error_budget(bench_factory(rate), engine, SYSTEMS[s][1], gain=g, frames=frames,
                                          settle=settle, gain_factors=modal_gain_factors(engine.n_modes, ho, cut),
                                          predict_at=at)
            results[label] |= {"gain": g, "ho_factor": ho, "controlled": cut, "frame_rate_hz": rate or None}
    plain = {s: {k: v for k, v in r.items() if k not in ARRAYS} for s, r in results.items()}
    data = {"sim": sim, "magnitude": magnitude, "seed": seed, "frames": frames, "settle": settle,
            "wind_m_s": wind_m_s or None, "systems": plain}
    wind = f", wind {wind_m_s:g} m/s" if wind_m_s else ""
    title = (f"Transfer functions, {sim}, magnitude {magnitude:g}, seed {seed}{wind}, "
             f"{rates_text(sorted({r['frame_rate_hz'] or 0.0 for r in results.values()}))}, "
             f"{frames - settle} frames")
    out = Path(out)
    figure = Figure(out / "transfer_functions.png", lambda p: plot_transfer_functions(results, p, title))
    text = (f"error budget, {sim}, magnitude {magnitude:g}, seed {seed}{wind}, nm rms (Strehl at 1.6 µm)\n"
            + budget_table(results))
    return EvalReport(text, data, out / "budget.json", (figure,), name_figures=False)
