"""Where the pyramid's light goes on the detector, and what the engine's crop geometry costs in noise.

Where it sits: behind ``rtc eval geometry`` (:mod:`rtc.cli.eval`). For each pupil margin (``wfs.pupil_margin_px``
of the simulator: dark pixels between the geometric pupil and its box) and each zero border of the engine's crops
(``border``, MagAO-X's ``zeroPad`` = 2), per sensor:

- the fraction of the pupil's photons that reaches the detector and the fraction the engine sees (the crops minus
  their border), from the noiseless flat-wavefront frame;
- the reconstruction noise of that geometry's own push-pull linear reconstructor (calibrated with the same border),
  nm rms summed over the modes, from ``draws`` noisy flat-wavefront frames at ``magnitude`` with the simulator's
  camera (photon, EMCCD excess, read noise): the sensitivity the lost light costs, with the pupil resolution it
  trades against (``draws = 0``: light fractions only, no calibration, e.g. for the MagAO-X size).

The unmodulated pyramid diffracts light outside its geometric pupils (the edges of the pupil images ring into the
gaps), so a border that is dark for the modulated sensor is not dark for it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["GeometryCase", "format_table", "measure_geometry"]

@dataclass(frozen=True)
class GeometryCase:
    """One row: a margin, a border and a sensor."""

    margin_px: int
    border_px: int
    modulated: bool


def _bench(sim: str, margin_px: int, seed: int) -> Any:
    from rtc.offline.datagen import sim_bench

    return sim_bench(sim, {"wfs": {"pupil_margin_px": int(margin_px)}}, seed)


def measure_geometry(sim: str, margins: tuple[int, ...], borders: tuple[int, ...], *, magnitude: float = 10.0,
                     draws: int = 200, seed: int = 0, progress: bool = True) -> list[dict]:
    """Light fractions and linear-reconstruction noise for every (margin, border, sensor).

    Returns
    -------
    list of dict
        One per case: ``sim``, ``margin_px``, ``border_px``, ``pupil_px``, ``sensor``, ``light_on_detector``,
        ``light_on_engine`` (fractions of the photons entering the pupil), ``noise_nm`` (nm rms over the modes),
        ``noise_ratio`` (to the first (margin, border) of the same sensor), ``magnitude``, ``draws`` (noise None
        with ``draws = 0``).
    """
    from rtc.offline.calibrate import SimBackend, calibrate
    from rtc.offline.progress import Progress

    if draws == 1 or draws < 0:
        raise ValueError("draws: 0 (light fractions only) or at least 2 noisy frames")
    cases = [GeometryCase(m, b, mod) for m in margins for b in borders for mod in (False, True)]
    rows: list[dict] = []
    bar = Progress(len(cases), "geometry", unit="cases", enabled=progress)
    benches: dict[int, Any] = {}
    for case in cases:
        bench = benches.get(case.margin_px)
        if bench is None:
            bench = benches[case.margin_px] = _bench(sim, case.margin_px, seed)
        backend = SimBackend(bench, case.modulated, border=case.border_px)
        sensor = backend.sensor
        wfs = sensor.wfs
        ref = sensor.reference_raw.astype(np.float64)
        mask = sensor.params.mask
        photons = float(wfs.photons)
        noise = None
        if draws:
            R = calibrate(backend, progress=False).control_matrix.astype(np.float64)
            rng = np.random.default_rng(np.random.SeedSequence([seed, case.margin_px, case.border_px,
                                                                case.modulated]))
            zero = np.zeros(sensor.n_modes)
            m0 = R @ sensor.preprocess(ref.astype(np.float32)).ravel().astype(np.float64)
            acc = 0.0
            for _ in range(draws):
                x = sensor.sense(zero, magnitude, rng).ravel().astype(np.float64)
                acc += float(np.sum((R @ x - m0) ** 2))
            noise = math.sqrt(acc / draws)
        cfg = bench.cfg.wfs
        rows.append({
            "sim": sim, "margin_px": case.margin_px, "border_px": case.border_px,
            "pupil_px": cfg.pupil_box_px - 2 * case.margin_px,
            "sensor": "modulated" if case.modulated else "unmodulated",
            "light_on_detector": float(ref.sum() / photons),
            "light_on_engine": float(ref[mask].sum() / photons),
            "noise_nm": noise, "magnitude": float(magnitude), "draws": int(draws),
        })
        bar.update(1)
    bar.close()
    first: dict[str, float] = {}
    for r in rows:
        first.setdefault(r["sensor"], r["noise_nm"])
        r["noise_ratio"] = None if r["noise_nm"] is None else r["noise_nm"] / first[r["sensor"]]
    return rows


def format_table(rows: list[dict]) -> str:
    """The rows as a readable table (one line per case)."""
    head = (f"{'margin px':>9} {'border px':>9} {'pupil px':>8} {'sensor':>11} {'on detector':>11} "
            f"{'on engine':>9} {'noise nm':>9} {'ratio':>6}")
    lines = [head]
    for r in rows:
        noise = ("-", "-") if r["noise_nm"] is None else (f"{r['noise_nm']:.1f}", f"{r['noise_ratio']:.3f}")
        lines.append(f"{r['margin_px']:9d} {r['border_px']:9d} {r['pupil_px']:8d} {r['sensor']:>11} "
                     f"{r['light_on_detector']:11.3f} {r['light_on_engine']:9.3f} {noise[0]:>9} {noise[1]:>6}")
    return "\n".join(lines)
