"""Closed-loop sweeps in simulated time: Strehl against guide-star magnitude, seeing and seed, per system.

Where it sits: behind ``rtc eval closed-loop`` (:mod:`rtc.cli.eval`). Each point runs the loop in this process in
lockstep with the simulator's timeline (:class:`sim_hw.timeline.Timeline`: exposures, sub-steps and the
1.5-frame delay of the config, so CPU speed does not matter) with the daemon's own pieces: the engine's
:class:`engines.Preprocessor`, the engine, :class:`rtc.daemon.loop.controller.ModalController` (leaky integrator,
CACAO mfilt semantics) and the M2C of the bench. What differs from ``rtc demo`` is only the transport (no
streams, no processes), so hundreds of points fit in a sweep.

Systems: ``cnn-unmod`` (the CNN on the unmodulated pyramid), ``linear-mod`` (push-pull linear reconstructor on
the 3 lambda/D modulated pyramid) and ``linear-unmod``. Every system gets its loop gain optimised per point over
``gains`` (the long-exposure Strehl decides); the linear + modulated baseline also over ``high_order_factors``: a
per-mode gain factor on the modes above half the DM cut-off, the usual modal gain split of modulated-pyramid
systems, which also compensates the optical gain that the pyramid loses at high orders under residual
turbulence (a per-mode gain is exactly an optical-gain compensation of the integrator). Every system can also be
run over ``controlled`` fractions: only the first fraction of the modes (lowest spatial frequencies first) is
controlled, the rest get gain 0 (the number of corrected modes, the other half of a modal gain optimisation: on
a faint star the high orders cost more noise than they correct), and over ``frame_rates`` (a faint star's loop runs
slower to collect more photons per frame, at the price of more servo lag). A point "closes" when
its long-exposure Strehl beats open loop by ``close_factor`` and its residual stays below the open-loop rms.

Results are one JSON file per (system, magnitude, seeing, seed, gain, factor) run under ``out/runs/``, so an
interrupted sweep resumes where it stopped; ``summarise`` picks the best gain per point. The runs go to local
processes or a Dask cluster (:class:`rtc.offline.runs.Backend`); the records do not depend on which.

Seeds: by default the best setting of a point is chosen on the same seeds it is reported on (in-sample: the
maximum of noisy means is biased up). With ``tune_seeds`` and ``report_seeds`` (disjoint) every setting runs on
the tuning seeds only, the best mean long-exposure Strehl there picks the point's setting, and only that setting
runs on the held-out seeds, which alone are reported: mean, standard error (sample std / sqrt(n)) and n, and for
system pairs (``pairs``, default every system against ``linear-mod``) the per-seed paired differences with
their mean and standard error (the same seed is the same turbulence and noise, so the pair's spread cancels).
A held-out run has the key of the same setting and seed in any earlier sweep, so earlier records are reused.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from conftree import bounds
from rtc.offline.runs import Backend, Runner, open_runner, run_missing

__all__ = [
    "BASE_SYSTEMS",
    "PAIR",
    "SYSTEMS",
    "SYSTEM_NAMES",
    "RunSpec",
    "SweepConfig",
    "choose_settings",
    "default_pairs",
    "error_bar_text",
    "load_system",
    "mean_se",
    "modal_gain_factors",
    "pair_member",
    "paired_differences",
    "pairs_table",
    "petal_table",
    "plot",
    "plot_petals",
    "run_one",
    "seeds_header",
    "seeds_text",
    "summarise",
    "sweep",
    "system_path",
    "table",
]

SYSTEMS = {"cnn-unmod": ("cnn_fp32.onnx", False), "linear-mod": ("linear_mod.npz", True),
           "linear-unmod": ("linear_unmod.npz", False), "cnn-faint-unmod": ("faint_cnn_fp32.onnx", False)}
"""system -> (model file suffix in the models directory, modulated pyramid?). ``cnn-faint-unmod`` is the
faint-star CNN of the bright/faint pair (``rtc/configs/train_<sim>_faint.toml``)."""
PAIR = "cnn-pair-unmod"
"""The bright/faint pair: runs the CNN (``cnn-unmod`` or ``cnn-faint-unmod``) the daemon's flux switch settles on
at the run's magnitude, with the threshold of the shipped loop config ``rtc/configs/<sim>_cnn.toml``."""
SYSTEM_NAMES = (*SYSTEMS, PAIR)
BASE_SYSTEMS = ("cnn-unmod", "linear-mod", "linear-unmod")
"""The three systems every comparison runs by default (the columns of the README's tables)."""


@dataclass(frozen=True)
class SweepConfig:
    """What ``rtc eval closed-loop`` runs."""

    sim: str = "small"
    systems: tuple[str, ...] = BASE_SYSTEMS
    magnitudes: tuple[float, ...] = (4.0, 8.0, 10.0, 12.0, 14.0)
    seeing: tuple[tuple[float, ...], ...] = ((0.16, 1.0),)
    """(r0 at 500 nm in m, wind-speed scale[, low-wind-effect petal piston rms in nm]) tuples (the third value
    needs the ELT-toy pupil: ``atmosphere.lwe_petal_rms_nm``)."""
    seeds: tuple[int, ...] = (1, 2)
    gains: tuple[float, ...] = (0.2, 0.35, 0.5, 0.7)
    gains_at: tuple[tuple[float, tuple[float, ...]], ...] = ()
    """(magnitude, gains) pairs that replace ``gains`` at those magnitudes (bright stars want high gains, faint
    ones low: one grid for all wastes runs at both ends)."""
    high_order_factors: tuple[float, ...] = (1.0, 1.5)
    """Per-mode gain factor on the upper half of the modes, tried for the linear + modulated baseline only."""
    controlled: tuple[float, ...] = (1.0,)
    """Fractions of the modes controlled (the first ones, lowest spatial frequencies), tried for every system."""
    mmse: tuple[float, ...] = (0.0,)
    """Regularisations tried for the linear systems (:mod:`rtc.offline.regularised`: the assumed noise-to-signal
    ratio of an MMSE-style reconstructor; 0: the shipped least-squares one)."""
    frame_rates: tuple[float, ...] = (0.0,)
    """WFS frame rates (Hz) tried for every system; 0: the sim config's (``timing.frame_rate_hz``). ``frames`` and
    ``settle`` stay frame counts, so a slower loop runs longer in simulated time."""
    leak: float = field(default=0.01, metadata=bounds(0.0, 1.0))
    frames: int = field(default=2000, metadata=bounds(10))
    settle: int = field(default=500, metadata=bounds(0))
    """Frames before the long exposure starts."""
    close_factor: float = 1.5
    models_dir: str = ""
    """Folder with ``<sim>_cnn_fp32.onnx``, ``<sim>_linear_mod.npz``, ``<sim>_linear_unmod.npz`` (default: shipped)."""
    tune_seeds: tuple[int, ...] = ()
    """Seeds every setting runs on; the best mean long-exposure Strehl over them picks each point's setting
    (empty: ``seeds``, which are then also the reported ones)."""
    report_seeds: tuple[int, ...] = ()
    """Held-out seeds (none of them a tuning seed): only each point's chosen setting runs on them, and they alone
    are reported (empty: ``seeds``, in-sample)."""
    pairs: tuple[tuple[str, str], ...] = ()
    """(A, B) system pairs whose per-seed differences A - B are summarised (empty: :func:`default_pairs`)."""

    @property
    def held_out(self) -> bool:
        """Settings tuned on some seeds and reported on others."""
        return bool(self.tune_seeds or self.report_seeds)

    @property
    def tuning_seeds(self) -> tuple[int, ...]:
        return self.tune_seeds if self.held_out else self.seeds

    @property
    def reported_seeds(self) -> tuple[int, ...]:
        return self.report_seeds if self.held_out else self.seeds

    def seed_problems(self) -> list[str]:
        """What is wrong with the seeds and pairs, in words (empty: nothing)."""
        out = []
        if self.held_out:
            if not self.tune_seeds or not self.report_seeds:
                out.append("--tune-seeds and --report-seeds go together (settings tuned on the first, reported "
                           "on the second)")
            both = sorted(set(self.tune_seeds) & set(self.report_seeds))
            if both:
                out.append(f"held-out seeds must not include a tuning seed (in both: {', '.join(map(str, both))})")
        named = ((("--tune-seeds", self.tune_seeds), ("--report-seeds", self.report_seeds)) if self.held_out
                 else (("--seeds", self.seeds),))
        for name, seeds in named:
            if len(set(seeds)) != len(seeds):
                out.append(f"{name}: each seed once")
        if not self.held_out and not self.seeds:
            out.append("--seeds: at least one")
        bad = [f"{a}:{b}" if a or b else "(an item without one ':')" for a, b in self.pairs
               if a == b or a not in self.systems or b not in self.systems]
        if bad:
            out.append(f"--pairs {' '.join(bad)}: two different systems of --systems each")
        return out


@dataclass(frozen=True)
class RunSpec:
    system: str
    magnitude: float
    r0_m: float
    wind_scale: float
    seed: int
    gain: float
    ho_factor: float = 1.0
    lwe_nm: float = 0.0
    controlled: float = 1.0
    frame_rate_hz: float = 0.0
    mmse: float = 0.0

    @property
    def key(self) -> str:
        # all absent at their defaults: the keys of earlier sweeps still resume
        lwe = f"_l{self.lwe_nm:g}" if self.lwe_nm else ""
        cut = f"_c{self.controlled:g}" if self.controlled != 1.0 else ""
        rate = f"_f{self.frame_rate_hz:g}" if self.frame_rate_hz else ""
        mmse = f"_a{self.mmse:g}" if self.mmse else ""
        return (f"{self.system}_m{self.magnitude:g}_r{self.r0_m:g}_w{self.wind_scale:g}{lwe}_s{self.seed}"
                f"_g{self.gain:g}_h{self.ho_factor:g}{cut}{rate}{mmse}")


def _specs(cfg: SweepConfig, seeds: Sequence[int] | None = None) -> list[RunSpec]:
    """Every setting of every point on ``seeds`` (default: the tuning seeds, which are ``cfg.seeds`` in-sample)."""
    out = []
    for system in cfg.systems:
        factors = cfg.high_order_factors if system == "linear-mod" else (1.0,)
        alphas = cfg.mmse if system.startswith("linear") else (0.0,)
        for mag in cfg.magnitudes:
            for r0, wind, *lwe in cfg.seeing:
                gains = dict(cfg.gains_at).get(mag, cfg.gains)
                for seed in (cfg.tuning_seeds if seeds is None else seeds):
                    for gain in gains:
                        out += [RunSpec(system, mag, r0, wind, seed, gain, h, lwe[0] if lwe else 0.0, c, f, a)
                                for h in factors for c in cfg.controlled for f in cfg.frame_rates for a in alphas]
    return out


def system_path(system: str, sim: str, models_dir: str = "") -> Path:
    """The model file of a system for a simulator config (the shipped models unless ``models_dir`` is given)."""
    from rtc.paths import MODELS_DIR

    return (Path(models_dir) if models_dir else MODELS_DIR) / f"{Path(sim).stem}_{SYSTEMS[system][0]}"


def load_system(system: str, sim: str, models_dir: str = "", *, mmse: float = 0.0, bench: Any = None) -> Any:
    """The engine of ``system`` for simulator config ``sim`` (shipped models unless ``models_dir``); a linear one
    regularised by ``mmse`` (:func:`rtc.offline.regularised.regularised_engine`, its prior from ``bench``, the
    file cached under ``$UPWFS_CACHE_DIR``)."""
    from engines import load_engine

    path = system_path(system, sim, models_dir)
    if mmse:
        from rtc.offline.regularised import regularised_engine
        from sim_hw.modes import cache_dir

        path = regularised_engine(path, bench, mmse, cache_dir() / "mmse")
    # fp32 pinned: a sweep must not depend on which file the loader finds faster on this machine today
    opts = {"threads": 1, "precision": "fp32"} if path.suffix == ".onnx" else {}
    return load_engine(path, provider="cpu", **opts)


def pair_member(sim: str, magnitude: float, bench: Any = None, models_dir: str = "") -> str:
    """The system of the pair (``cnn-unmod`` or ``cnn-faint-unmod``) the daemon's switch runs at ``magnitude``:
    :class:`rtc.daemon.loop.flux_switch.FluxSwitch` with the shipped loop config's threshold, fed the mean flux the
    preprocessing of the bright CNN sums on this bench (a steady star: the decision after the first look)."""
    from rtc.daemon.process.config import load_loop_config
    from rtc.daemon.loop.flux_switch import FluxSwitch
    from rtc.offline.datagen import sim_bench
    from rtc.offline.sensing import SimSensor
    from rtc.paths import CONFIGS_DIR

    stem = Path(sim).stem
    loop_cfg = load_loop_config(CONFIGS_DIR / f"{stem}_cnn.toml").engine
    if not loop_cfg.faint_path:
        raise ValueError(f"{PAIR}: rtc/configs/{stem}_cnn.toml has no engine.faint_path")
    engine = load_system("cnn-unmod", sim, models_dir)
    sensor = SimSensor(bench if bench is not None else sim_bench(sim), False,
                       border=engine.metadata.preprocess.border)
    switch = FluxSwitch(loop_cfg.faint_below_flux, loop_cfg.faint_hysteresis)
    switch.decide(sensor.mean_flux(magnitude), 1)
    return "cnn-faint-unmod" if switch.faint else "cnn-unmod"


COLOURS = {"cnn-unmod": "tab:blue", "linear-mod": "tab:red", "linear-unmod": "tab:green",
           "cnn-faint-unmod": "tab:purple", PAIR: "black"}
LABELS = {"cnn-unmod": "CNN (bright-trained) + unmodulated", "linear-mod": "linear + modulated 3 λ/D",
          "linear-unmod": "linear + unmodulated", "cnn-faint-unmod": "CNN (faint-trained) + unmodulated",
          PAIR: "CNN pair, flux switch + unmodulated (runs one of the two CNNs)"}


def modal_gain_factors(n_modes: int, ho_factor: float = 1.0, controlled: float = 1.0) -> np.ndarray | None:
    """Per-mode gain factors: ``ho_factor`` on the upper half of the modes, 0 on the modes past the first
    ``controlled`` fraction (at least one mode stays controlled); None when both leave every gain at 1."""
    if not 0.0 < controlled <= 1.0:
        raise ValueError(f"controlled fraction {controlled:g}: must be in (0, 1]")
    if ho_factor == 1.0 and controlled == 1.0:
        return None
    f = np.ones(n_modes, np.float32)
    f[n_modes // 2:] = ho_factor
    f[max(1, int(round(controlled * n_modes))):] = 0.0
    return f


def run_one(spec: RunSpec, cfg: SweepConfig) -> dict[str, Any]:
    """One closed-loop run; returns its Strehl (short median, long), residual rms and whether it closed."""
    from rtc.offline.loopsim import engine_reconstructor, simulate
    from sim_hw import build_bench, load_sim_config

    overrides = {"photons": {"magnitude": spec.magnitude},
                 "atmosphere": {"r0_m": spec.r0_m, "wind_scale": spec.wind_scale}}
    if spec.lwe_nm:
        overrides["atmosphere"]["lwe_petal_rms_nm"] = spec.lwe_nm
    if spec.frame_rate_hz:
        overrides["timing"] = {"frame_rate_hz": spec.frame_rate_hz}
    bench = build_bench(load_sim_config(cfg.sim, overrides), spec.seed)
    system = pair_member(cfg.sim, spec.magnitude, bench, cfg.models_dir) if spec.system == PAIR else spec.system
    engine = load_system(system, cfg.sim, cfg.models_dir, mmse=spec.mmse, bench=bench)
    n = engine.n_modes
    res = simulate(bench, SYSTEMS[system][1], engine_reconstructor(engine), n, gain=spec.gain, leak=cfg.leak,
                   gain_factors=modal_gain_factors(n, spec.ho_factor, spec.controlled), frames=cfg.frames,
                   settle=cfg.settle)
    return {**asdict(spec), "key": spec.key, "engine": system, **res.summary(), "frames": cfg.frames,
            "settle": cfg.settle, "loop_rate_hz": bench.cfg.timing.frame_rate_hz}


def _point(r: dict) -> tuple:
    """(system, magnitude, r0, wind, lwe) of a run record: what a summary row is."""
    return (r["system"], r["magnitude"], r["r0_m"], r["wind_scale"], r.get("lwe_nm", 0.0))


def _setting(r: dict) -> tuple[float, float, float, float, float]:
    """(gain, high-order factor, controlled fraction, frame rate asked for, regularisation) of a run record: what
    is tuned."""
    return (r["gain"], r["ho_factor"], r.get("controlled", 1.0), r.get("frame_rate_hz", 0.0), r.get("mmse", 0.0))


def choose_settings(runs: Iterable[dict], seeds: Iterable[int] | None = None) -> dict[tuple, tuple]:
    """point -> the setting with the best mean long-exposure Strehl over the runs on ``seeds`` (None: every run).
    Ties go to the setting met first."""
    keep = None if seeds is None else set(seeds)
    groups: dict[tuple, dict[tuple, list[float]]] = {}
    for r in runs:
        if keep is None or r["seed"] in keep:
            groups.setdefault(_point(r), {}).setdefault(_setting(r), []).append(r["strehl_long"])
    return {p: max(by.items(), key=lambda item: float(np.mean(item[1])))[0] for p, by in groups.items()}


def _report_specs(cfg: SweepConfig, chosen: dict[tuple, tuple]) -> list[RunSpec]:
    """Each point's chosen setting on every held-out seed."""
    return [RunSpec(system, mag, r0, wind, seed, gain, ho, lwe, cut, rate, a)
            for (system, mag, r0, wind, lwe), (gain, ho, cut, rate, a) in chosen.items() for seed in cfg.report_seeds]


def sweep(cfg: SweepConfig, out: str | Path, *, workers: int = 2, progress: bool = True,
          backend: Backend | None = None, runner: Runner | None = None,
          unit: Callable[[RunSpec, SweepConfig], dict] | None = None, where: str = "") -> list[dict]:
    """Run every missing point of ``cfg``; returns all run records (tuning runs, then the held-out runs of each
    point's chosen setting when ``cfg.held_out``). Where: ``runner`` (open), else ``backend``, else ``workers``
    local processes (:func:`rtc.offline.runs.run_missing`). ``unit``: the run function (default :func:`run_one`;
    module-level, for the worker processes); ``where``: the backend, for the progress line."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "sweep_config.json").write_text(json.dumps(asdict(cfg), indent=1))
    unit = unit or run_one
    if runner is None:
        backend = backend or Backend(workers=workers)
        with open_runner(backend) as opened:
            return sweep(cfg, out, progress=progress, runner=opened, unit=unit, where=backend.describe())
    label = "closed-loop sweep" + (f" ({where})" if where else "")
    specs = _specs(cfg)
    runs = run_missing(specs, unit, cfg, out, label + (f", tuning seeds {seeds_text(cfg.tune_seeds)}"
                                                       if cfg.held_out else ""), progress=progress, runner=runner)
    records = [runs[s.key] for s in specs]
    if cfg.held_out:
        held = _report_specs(cfg, choose_settings(records, cfg.tune_seeds))
        runs = run_missing(held, unit, cfg, out, f"{label}, held-out seeds {seeds_text(cfg.report_seeds)}",
                           progress=progress, runner=runner)
        records += [runs[s.key] for s in held]
    return records


def seeds_text(seeds: Iterable[int]) -> str:
    """``(1, 2)`` -> ``"1, 2"``; runs of three or more consecutive seeds as ranges: ``(5, ..., 12)`` -> ``"5-12"``."""
    seeds = sorted(set(seeds))
    parts, i = [], 0
    while i < len(seeds):
        j = i
        while j + 1 < len(seeds) and seeds[j + 1] == seeds[j] + 1:
            j += 1
        parts += [f"{seeds[i]}-{seeds[j]}"] if j - i >= 2 else [str(s) for s in seeds[i:j + 1]]
        i = j + 1
    return ", ".join(parts)


def mean_se(values: Sequence[float]) -> tuple[float, float | None, int]:
    """(mean, standard error, n) of ``values``: the standard error is the sample standard deviation (ddof 1) over
    sqrt(n); None for fewer than two values."""
    v = np.asarray(values, np.float64)
    n = len(v)
    se = float(v.std(ddof=1) / np.sqrt(n)) if n > 1 else None
    return float(v.mean()), se, n


def _r(x: float | None, digits: int = 4) -> float | None:
    return None if x is None else round(float(x), digits)


def default_pairs(systems: Sequence[str]) -> tuple[tuple[str, str], ...]:
    """Every system against the modulated linear baseline (none without it)."""
    return tuple((s, "linear-mod") for s in systems if s != "linear-mod") if "linear-mod" in systems else ()


def summarise(runs: list[dict], *, tune_seeds: Sequence[int] = (), report_seeds: Sequence[int] = (),
              pairs: Sequence[tuple[str, str]] = ()) -> list[dict]:
    """One row per (system, magnitude, seeing): the best gain (and factor, controlled fraction, frame rate) and the
    statistics of the long-exposure Strehl over the reported seeds (mean, std, standard error, n, per-seed values).

    ``tune_seeds`` and ``report_seeds`` given: the setting is chosen on the tuning seeds' runs only and the row
    reports the held-out seeds' runs of that setting; otherwise chosen and reported on every run (in-sample).
    ``pairs``: (A, B) systems whose per-seed differences A - B go into A's rows (:func:`paired_differences`)."""
    held_out = bool(tune_seeds or report_seeds)
    if held_out and (not tune_seeds or not report_seeds or set(tune_seeds) & set(report_seeds)):
        raise ValueError(f"tuning seeds {list(tune_seeds)} and held-out seeds {list(report_seeds)} must both be "
                         "given and share no seed")
    chosen = choose_settings(runs, tune_seeds if held_out else None)
    tuned: dict[tuple, list[dict]] = {}
    reported: dict[tuple, list[dict]] = {}
    for r in runs:
        p = _point(r)
        if _setting(r) != chosen.get(p):
            continue
        if not held_out or r["seed"] in tune_seeds:
            tuned.setdefault(p, []).append(r)
        if not held_out or r["seed"] in report_seeds:
            reported.setdefault(p, []).append(r)
    rows = []
    for p in sorted(chosen):
        (system, mag, r0, wind, lwe), (gain, ho, cut, rate, mmse) = p, chosen[p]
        best = sorted({r["seed"]: r for r in reported.get(p, [])}.values(), key=lambda r: r["seed"])
        if not best:
            raise ValueError(f"no run of {system} at magnitude {mag:g} on the held-out seeds "
                             f"{seeds_text(report_seeds)} with its chosen setting")
        le = np.array([r["strehl_long"] for r in best])
        mean, se, n = mean_se(le)
        short = np.array([r["strehl_short_median"] for r in best])
        rows.append({"system": system, "magnitude": mag, "r0_m": r0, "wind_scale": wind, "gain": gain,
                     "ho_factor": ho, "controlled": cut, "frame_rate_hz": best[0].get("loop_rate_hz", rate),
                     "mmse": mmse,
                     "seeds": n, "strehl_long_mean": round(mean, 4),
                     "strehl_long_std": round(float(le.std()), 4), "strehl_short_mean": round(float(short.mean()), 4),
                     "resid_rms_nm_mean": round(float(np.mean([r["resid_rms_nm_median"] for r in best])), 1),
                     "closes": all(r["closes"] for r in best), "engine": best[0].get("engine", system),
                     "lwe_nm": lwe, "n": n, "strehl_long_se": _r(se),
                     "report_seeds": [int(r["seed"]) for r in best],
                     "strehl_long_values": [round(float(v), 6) for v in le],
                     "tune_seeds": sorted({int(r["seed"]) for r in tuned.get(p, [])}),
                     "held_out": held_out})
        if held_out:
            rows[-1]["strehl_long_tune_mean"] = round(float(np.mean([r["strehl_long"] for r in tuned[p]])), 4)
        if "petal_rms_nm_median" in best[0]:
            rows[-1]["petal_rms_nm_mean"] = round(float(np.mean([r["petal_rms_nm_median"] for r in best])), 2)
            rows[-1]["petal_rms_nm_p95_mean"] = round(float(np.mean([r["petal_rms_nm_p95"] for r in best])), 2)
            rows[-1]["open_loop_petal_rms_nm_mean"] = round(float(np.mean(
                [r.get("open_loop_petal_rms_nm_median", np.nan) for r in best])), 2)
    return paired_differences(rows, pairs)


def paired_differences(rows: list[dict], pairs: Sequence[tuple[str, str]]) -> list[dict]:
    """Add to the rows of each pair's first system A its ``paired_differences``: per point, the long-exposure
    Strehl of A minus B's on each seed both report (each at its own chosen setting), with their mean, standard
    error (sample std / sqrt(n)) and n. Returns ``rows``."""
    index = {(r["system"], r["magnitude"], r["r0_m"], r["wind_scale"], r.get("lwe_nm", 0.0)): r for r in rows}
    for a, b in pairs:
        for (system, *cond), ra in index.items():
            rb = index.get((b, *cond))
            if system != a or rb is None:
                continue
            va = dict(zip(ra["report_seeds"], ra["strehl_long_values"]))
            vb = dict(zip(rb["report_seeds"], rb["strehl_long_values"]))
            seeds = sorted(set(va) & set(vb))
            if not seeds:
                continue
            d = [va[s] - vb[s] for s in seeds]
            mean, se, n = mean_se(d)
            ra.setdefault("paired_differences", []).append(
                {"against": b, "seeds": seeds, "n": n, "differences": [round(x, 6) for x in d],
                 "mean": round(mean, 4), "se": _r(se)})
    return rows


def _conditions(r: dict) -> tuple[float, float, float]:
    return (r["r0_m"], r["wind_scale"], r.get("lwe_nm", 0.0))


def _conditions_text(r0: float, wind: float, lwe: float) -> str:
    return f"r0 {r0:g} m at 500 nm, wind x{wind:g}" + (f", LWE petal piston {lwe:g} nm rms" if lwe else "")


def _se(r: dict) -> float | None:
    """The row's standard error (rows of older summaries: from their std, ddof 0, and seed count)."""
    if "strehl_long_se" in r:
        return r["strehl_long_se"]
    n = r.get("seeds", 1)
    return r["strehl_long_std"] * np.sqrt(n / (n - 1)) / np.sqrt(n) if n > 1 else None


def _n_text(rows: list[dict]) -> str:
    """How many seeds the rows report: ``"8"`` or ``"4-8"``."""
    ns = sorted({r.get("n", r.get("seeds", 1)) for r in rows})
    return f"{ns[0]}" if len(ns) == 1 else f"{ns[0]}-{ns[-1]}"


def error_bar_text(rows: list[dict]) -> str:
    """What a figure's error bars are, for its axis label.

    For example ``"± s.e. over 8 held-out seeds"``, or ``"over 2 seeds"`` in-sample.
    """
    held = bool(rows) and all(r.get("held_out") for r in rows)
    return f"± s.e. over {_n_text(rows)} {'held-out ' if held else ''}seeds"


def seeds_header(rows: list[dict]) -> str:
    """The table's line on the seeds: which chose the settings, which are reported, and what the cells are."""
    tune = sorted({s for r in rows for s in r.get("tune_seeds", [])})
    rep = sorted({s for r in rows for s in r.get("report_seeds", [])})
    cell = (f"cells: mean +- s.e. (sample std / sqrt(n)) of the long-exposure Strehl over n = {_n_text(rows)} "
            "seeds")
    if rows and all(r.get("held_out") for r in rows):
        few = " (fewer than 8 held-out seeds)" if min(r.get("n", 0) for r in rows) < 8 else ""
        return (f"settings chosen per point on the mean over tuning seeds {seeds_text(tune)}; reported on the "
                f"held-out seeds {seeds_text(rep)} only{few}\n{cell}")
    return (f"settings chosen and reported on the same seeds {seeds_text(rep)} (in-sample: the best mean is biased "
            f"up; --tune-seeds / --report-seeds hold seeds out)\n{cell}")


def table(rows: list[dict], show_rate: bool | None = None) -> str:
    """The sweep's table: long-exposure Strehl per magnitude and system, with the chosen settings.

    Cells are the mean and standard error over the reported seeds, with the chosen gain (and frame rate where
    ``show_rate``; default: where the rows chose different ones); the table starts with the seeds that chose
    the settings and those reported, and ends with the paired differences.
    """
    systems = list(dict.fromkeys(r["system"] for r in rows))
    seeing = sorted({_conditions(r) for r in rows})
    if show_rate is None:
        show_rate = len({r.get("frame_rate_hz", 0.0) for r in rows}) > 1
    cut = any(r.get("controlled", 1.0) != 1.0 for r in rows)
    width = 26 + 6 * cut + 8 * show_rate  # room for "g 0.15,c0.25,1000Hz"
    lines = [seeds_header(rows), ""] if rows else []
    for cond in seeing:
        sub = [r for r in rows if _conditions(r) == cond]
        mags = sorted({r["magnitude"] for r in sub})
        lines.append(f"long-exposure Strehl, {_conditions_text(*cond)} (gain[, high-order factor][, c: "
                     "fraction of modes controlled][, a: MMSE regularisation][, frame rate where several ran; "
                     "none: the config's]; "
                     "* = does not close)")
        lines.append(f"{'mag':>5} | " + " | ".join(f"{s:>{width}}" for s in systems))
        for m in mags:
            cells = []
            for s in systems:
                r = next((x for x in sub if x["system"] == s and x["magnitude"] == m), None)
                if r is None:
                    cells.append(f"{'-':>{width}}")
                    continue
                g = (f"g {r['gain']:g}" + (f",{r['ho_factor']:g}" if r["ho_factor"] != 1.0 else "")
                     + (f",c{r['controlled']:g}" if r.get("controlled", 1.0) != 1.0 else "")
                     + (f",a{r['mmse']:g}" if r.get("mmse") else "")
                     + (f",{r['frame_rate_hz']:g}Hz" if show_rate and r.get("frame_rate_hz") else ""))
                mark = "" if r["closes"] else "*"
                se = _se(r)
                err = f"+-{se:.3f}" if se is not None else " " * 7
                cells.append(f"{r['strehl_long_mean']:.3f}{err} {g:>{width - 17}}{mark:1}".rjust(width))
            lines.append(f"{m:5g} | " + " | ".join(cells))
        lines.append("")
    paired = pairs_table(rows)
    return "\n".join(lines + ([paired, ""] if paired else []))


def pairs_table(rows: list[dict]) -> str:
    """The paired differences of the rows (:func:`paired_differences`): per seeing and magnitude, one column per
    pair, mean +- s.e. (n) of the per-seed difference of the long-exposure Strehl ('' when there are none)."""
    pairs = list(dict.fromkeys((r["system"], d["against"]) for r in rows for d in r.get("paired_differences", [])))
    if not pairs:
        return ""
    names = [f"{a} - {b}" for a, b in pairs]
    w = max(24, *(len(n) for n in names))
    lines = [("paired differences of the long-exposure Strehl, A - B on each seed both report (same seed: same "
              "turbulence and noise), each system at its chosen setting: mean +- s.e. (n seeds)")]
    for cond in sorted({_conditions(r) for r in rows if r.get("paired_differences")}):
        lines.append(_conditions_text(*cond))
        lines.append(f"{'mag':>5} | " + " | ".join(f"{n:>{w}}" for n in names))
        sub = [r for r in rows if _conditions(r) == cond]
        for m in sorted({r["magnitude"] for r in sub}):
            cells = []
            for a, b in pairs:
                r = next((x for x in sub if x["system"] == a and x["magnitude"] == m), None)
                d = next((d for d in (r or {}).get("paired_differences", []) if d["against"] == b), None)
                if d is None:
                    cells.append(f"{'-':>{w}}")
                    continue
                err = f"+-{d['se']:.3f}" if d["se"] is not None else ""
                cells.append(f"{d['mean']:+.3f}{err} (n {d['n']})".rjust(w))
            lines.append(f"{m:5g} | " + " | ".join(cells))
    return "\n".join(lines)


def photons_per_subaperture(sim: str) -> Callable[[float], float]:
    """magnitude -> detected photons per WFS subaperture and frame on the bench of ``sim`` (all four pupils' light
    over the subapertures of one pupil image: the count the pyramid literature quotes)."""
    from sim_hw import build_bench, load_sim_config

    bench = build_bench(load_sim_config(sim))
    w = bench.cfg.wfs
    d_px = w.pupil_box_px - 2 * w.pupil_margin_px              # pupil diameter on the detector, px
    n_sub = float(bench.mask.mean()) * d_px ** 2                # its illuminated pixels
    return lambda m: bench.photons_per_frame(m) / n_sub


def plot(rows: list[dict], path: str | Path, title: str,
         photons: Callable[[float], float] | None = None) -> None:
    """PNG: long-exposure Strehl against magnitude, error bars the standard error over the reported seeds (the
    axis says over how many), open markers where a loop fails; with ``photons`` (:func:`photons_per_subaperture`)
    a top axis in photons per subaperture and frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seeing = sorted({_conditions(r) for r in rows})
    fig, axes = plt.subplots(1, len(seeing), figsize=(6.5 * len(seeing) + 0.5, 5.2), squeeze=False)
    colours, labels = COLOURS, LABELS
    members = {r["system"] for r in rows} & {"cnn-unmod", "cnn-faint-unmod"}
    for ax, cond in zip(axes[0], seeing):
        for system in dict.fromkeys(r["system"] for r in rows):
            sub = sorted((r for r in rows if r["system"] == system and _conditions(r) == cond),
                         key=lambda r: r["magnitude"])
            m = np.array([r["magnitude"] for r in sub])
            s = np.array([r["strehl_long_mean"] for r in sub])
            e = np.array([_se(r) or 0.0 for r in sub])
            ok = np.array([r["closes"] for r in sub], bool)
            c = colours.get(system, "k")
            # the pair runs one of its members at each point: a wide pale band under them, so both stay visible
            style = ({"lw": 6, "alpha": 0.25, "zorder": 1} if system == PAIR and members
                     else {"lw": 1.2, "zorder": 2})
            ax.errorbar(m, s, yerr=e, color=c, capsize=3, label=labels.get(system, system), **style)
            if (~ok).any():
                ax.plot(m[~ok], s[~ok], "o", mfc="white", mec=c, ms=7, label=f"{labels.get(system, system)}: "
                        "does not close")
        ax.set_xlabel("guide-star magnitude")
        ax.set_ylabel(f"on-axis long-exposure Strehl at 1.6 µm\n(mean {error_bar_text(rows)})")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.set_title(_conditions_text(*cond), fontsize=9)
        if photons is not None:
            mags = sorted({r["magnitude"] for r in rows})
            top = ax.secondary_xaxis("top")
            top.set_xticks(mags, [f"{photons(m):.3g}" for m in mags], fontsize=8)
            top.set_xlabel("photons per subaperture and frame", fontsize=8)
    handles, names = axes[0][-1].get_legend_handles_labels()
    fig.legend(handles, names, fontsize=8, loc="lower center", ncol=2, frameon=False)  # below: hides no data
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.03 + 0.04 * ((len(names) + 1) // 2), 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def petal_table(rows: list[dict]) -> str:
    """Differential petal piston of the residual (nm, median over frames, mean over seeds) against the LWE strength,
    per magnitude, one column per system, at each system's best-Strehl gain."""
    rows = [r for r in rows if "petal_rms_nm_mean" in r]
    systems = list(dict.fromkeys(r["system"] for r in rows))
    lines = ["petal piston residual, nm rms over the 6 petals (median over frames; p95 in brackets; "
             "* = does not close)"]
    for mag in sorted({r["magnitude"] for r in rows}):
        for r0, wind in sorted({(r["r0_m"], r["wind_scale"]) for r in rows if r["magnitude"] == mag}):
            here = [r for r in rows if (r["magnitude"], r["r0_m"], r["wind_scale"]) == (mag, r0, wind)]
            lines.append(f"magnitude {mag:g}, r0 {r0:g} m at 500 nm, wind x{wind:g}")
            lines.append(f"{'LWE nm':>7} | {'open loop':>9} | " + " | ".join(f"{s:>24}" for s in systems))
            for lwe in sorted({r["lwe_nm"] for r in here}):
                cells, ol = [], np.nan
                for system in systems:
                    r = next((x for x in here if x["system"] == system and x["lwe_nm"] == lwe), None)
                    if r is not None:
                        ol = r.get("open_loop_petal_rms_nm_mean", np.nan)
                    cells.append(f"{'-':>24}" if r is None else
                                 f"{r['petal_rms_nm_mean']:7.1f} [{r['petal_rms_nm_p95_mean']:6.1f}] "
                                 f"S {r['strehl_long_mean']:.2f}{'' if r['closes'] else '*'}".rjust(24))
                lines.append(f"{lwe:7g} | {ol:9.1f} | " + " | ".join(cells))
    return "\n".join(lines)


def plot_petals(rows: list[dict], path: str | Path, title: str) -> None:
    """PNG: residual petal piston (nm) and long-exposure Strehl against the LWE petal-piston rms, per magnitude."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in rows if "petal_rms_nm_mean" in r]
    panels = sorted({(r["magnitude"], r["r0_m"], r["wind_scale"]) for r in rows})
    fig, axes = plt.subplots(2, len(panels), figsize=(5.0 * len(panels) + 2.5, 7.0), squeeze=False)
    for j, (mag, r0, wind) in enumerate(panels):
        here = [r for r in rows if (r["magnitude"], r["r0_m"], r["wind_scale"]) == (mag, r0, wind)]
        for system in dict.fromkeys(r["system"] for r in here):
            sub = sorted((r for r in here if r["system"] == system), key=lambda r: r["lwe_nm"])
            x = np.array([r["lwe_nm"] for r in sub])
            c, label = COLOURS.get(system, "k"), LABELS.get(system, system)
            axes[0][j].plot(x, [r["petal_rms_nm_mean"] for r in sub], "o-", color=c, label=label)
            axes[1][j].plot(x, [r["strehl_long_mean"] for r in sub], "o-", color=c, label=label)
            bad = np.array([not r["closes"] for r in sub], bool)
            if bad.any():
                axes[1][j].plot(x[bad], np.array([r["strehl_long_mean"] for r in sub])[bad], "o", mfc="white",
                                mec=c, ms=8, label=f"{label}: does not close")
        ol = sorted({(r["lwe_nm"], r.get("open_loop_petal_rms_nm_mean", np.nan)) for r in here})
        axes[0][j].plot([o[0] for o in ol], [o[1] for o in ol], "s--", color="grey", lw=1, ms=4,
                        label="open loop (turbulence + LWE)")
        axes[0][j].set_ylabel(f"residual petal piston (nm rms)\n(mean over {_n_text(rows)} seeds)")
        axes[0][j].set_yscale("log")
        axes[0][j].set_title(f"magnitude {mag:g}, r0 {r0:g} m at 500 nm, wind x{wind:g}", fontsize=9)
        axes[1][j].set_ylabel(f"long-exposure Strehl at 1.6 µm\n(mean over {_n_text(rows)} seeds)")
        axes[1][j].set_xlabel("LWE differential petal piston (nm rms per petal)")
        axes[1][j].set_ylim(0, 1)
        for ax in axes[:, j]:
            ax.grid(alpha=0.3)
    seen: dict = {}
    for ax in axes.ravel():  # every panel's entries: a system may fail to close in one panel only
        for h, n in zip(*ax.get_legend_handles_labels()):
            seen.setdefault(n, h)
    axes[0][-1].legend(list(seen.values()), list(seen.keys()), fontsize=8, loc="upper left",
                       bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
