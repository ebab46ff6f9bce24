"""Ship a training run: copy its models into ``engines/models`` as ``<name>_*``, evaluate them, write the record.

Where it sits: the last step of ``rtc train --ship DIR`` (:mod:`rtc.cli.train`), after
:func:`rtc.offline.train.run_training`. ``<name>_models.json`` keeps the reproducing command, every setting, the
validation metrics and the dynamic-range medians of the shipped files.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

__all__ = ["ship", "remake_int8", "validation_frames"]


def ship(summary: dict, dest: str | Path, name: str, command: str, *, ran_as: str = "",
         progress: bool = True) -> dict:
    """Copy the run's models into ``dest`` as ``<name>_*`` files, evaluate them, write ``<name>_models.json``.

    Returns
    -------
    dict
        The ``<name>_models.json`` content.
    """
    from engines import load_engine
    from rtc.offline.datagen import sim_bench
    from rtc.offline.evaluate import (
        DynamicRangeConfig,
        EvalCase,
        dynamic_range,
        summary_table,
    )

    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    out = Path(summary["out_dir"])
    files = {f"{name}_cnn_fp32.onnx": Path(summary["export"]["files"]["fp32"]),
             f"{name}_linear_unmod.npz": out / "linear_unmod.npz"}
    if "fp16" in summary["export"]["files"]:
        files[f"{name}_cnn_fp16.onnx"] = Path(summary["export"]["files"]["fp16"])
    if "int8" in summary["export"]["files"]:  # fp32 + int8 dense layers: the CPU loader's faster accurate choice
        files[f"{name}_cnn_int8.onnx"] = Path(summary["export"]["files"]["int8"])
    if (out / "linear_mod.npz").exists():
        files[f"{name}_linear_mod.npz"] = out / "linear_mod.npz"
    for target, src in files.items():
        shutil.copyfile(src, dest / target)
    sim = summary["config"]["sim"]["name"]
    bench = sim_bench(sim, None, summary["config"]["sim"]["seed"])
    cases = [EvalCase("unmod+cnn", load_engine(dest / f"{name}_cnn_fp32.onnx", provider="cpu", precision="fp32",
                                               spin=False), False,
                      f"{name}_cnn_fp32.onnx"),
             EvalCase("unmod+linear", load_engine(dest / f"{name}_linear_unmod.npz"), False,
                      f"{name}_linear_unmod.npz")]
    if f"{name}_cnn_fp16.onnx" in files:  # ORT CPU runs it in fp32: this measures the fp16 weight rounding
        cases.append(EvalCase("unmod+cnn-fp16", load_engine(dest / f"{name}_cnn_fp16.onnx", provider="cpu",
                                                            spin=False), False, f"{name}_cnn_fp16.onnx"))
    if f"{name}_linear_mod.npz" in files:
        cases.append(EvalCase("mod+linear", load_engine(dest / f"{name}_linear_mod.npz"), True,
                              f"{name}_linear_mod.npz"))
    dr = dynamic_range(bench, cases, DynamicRangeConfig(), progress=progress)
    doc = {
        "reproduce": command,
        "ran_as": ran_as or command,
        "note": "--out only chooses the run directory; every stage is seeded (data: SeedSequence([seed, chunk]); "
                "training: torch seed + seeded splits/order), so a rerun reproduces the metrics, not "
                "necessarily the bits (torch CPU kernels are not bit-deterministic across thread schedules)",
        "files": {k: {"bytes": (dest / k).stat().st_size} for k in files},
        "config": summary["config"],  # every setting of the run (the TOML after --set overrides)
        "data": summary["data"],
        "validation": {
            "val_rel_rms_linear_only": summary["train"]["val_loss_initial"],
            "val_rel_rms_best": summary["train"]["best_val_loss"],
            "best_epoch": summary["train"]["best_epoch"],
            "export_errors": summary["export"]["errors"],
        },
        "linear": {k: {kk: vv for kk, vv in v.items() if kk != "file"} for k, v in summary["linear"].items()},
        "timings_s_this_invocation": summary["timings_s"],
        "train_wall_s": round(sum(h["wall_s"] for h in summary["history"]), 1),
        "train_history": [{k: (round(v, 5) if isinstance(v, float) else v) for k, v in h.items()}
                          for h in summary["history"]],
        "dynamic_range": {"rms_nm": dr["rms_nm"], "magnitudes": dr["magnitudes"],
                          "median": {f"{r['case']}@{r['magnitude'] or 'noiseless'}": r["rel_error_median"]
                                     for r in dr["cases"]}},
    }
    (dest / f"{name}_models.json").write_text(json.dumps(doc, indent=1))
    for mag in dr["magnitudes"]:
        print(summary_table(dr, mag) + "\n")
    return doc


def validation_frames(fp32_path: str | Path, n: int, seed: int = 0) -> np.ndarray:
    """``n`` preprocessed frames (n, 4, P, P) for the simulator and sensor a model was made for (its metadata's
    ``sim`` and ``sensor``): wavefronts log-uniform 5-400 nm rms, PSD index -2.5 to -1.5, magnitudes 0-12, a
    quarter noiseless; seeded."""
    from engines import load_engine
    from rtc.offline.datagen import SampleDrawer, sim_bench
    from rtc.offline.screens import draw_log_uniform
    from rtc.offline.sensing import SimSensor

    meta = load_engine(fp32_path, provider="cpu", warmup=0, precision="fp32").metadata
    extra = meta.extra if isinstance(meta.extra, dict) else {}
    sim, sensor = str(extra.get("sim") or ""), str(extra.get("sensor") or "unmodulated")
    if not sim:
        raise ValueError(f"{fp32_path}: its metadata names no simulator ('sim'): give --data")
    rng = np.random.default_rng(seed)
    drawer = SampleDrawer(SimSensor(sim_bench(sim, seed=seed), sensor == "modulated"))
    mag = rng.uniform(0.0, 12.0, n)
    mag[rng.random(n) < 0.25] = np.nan
    return drawer.make(rng, draw_log_uniform(rng, 5.0, 400.0, n), rng.uniform(-2.5, -1.5, n), mag)["x"]


def remake_int8(fp32_path: str | Path, x: np.ndarray | None = None, n_val: int = 256, seed: int = 0) -> dict:
    """Write (again) ``X_int8.onnx`` next to ``X_fp32.onnx`` (:func:`engines.training.quantize.make_int8_sibling`),
    its accuracy bound measured on ``x`` or on :func:`validation_frames`. Returns the errors and the layout."""
    from engines.training.quantize import make_int8_sibling

    fp32_path = Path(fp32_path)
    if not fp32_path.name.endswith("_fp32.onnx"):
        raise ValueError(f"{fp32_path}: the FP32 file must be named X_fp32.onnx (its sibling is X_int8.onnx)")
    dst = fp32_path.with_name(fp32_path.name[: -len("_fp32.onnx")] + "_int8.onnx")
    frames = validation_frames(fp32_path, n_val, seed) if x is None else x
    got = make_int8_sibling(fp32_path, dst, frames)
    if got is None:
        raise ValueError(f"{fp32_path}: nothing to quantise (no dense layer of the exported layout)")
    return {"file": str(dst), "n_val": int(len(frames)), **got}
