"""``rtc bench hotpath``: the daemon's per-frame CPU cost, reference frame versus trimmed, interleaved in one run.

Where it sits: in-process (camera write and :meth:`RtcLoop.step` in one thread, no wake-up), on the shipped small
loop configs (their engines, M2C, gains, limits and safety, loop closed), fed with ~50 realistic frames of the
small simulator made once (``sim_hw``: random modal wavefronts at a bright magnitude, photon and camera noise),
unmodulated frames for the CNN, modulated ones for ``small_linear_mod``. One :class:`RtcLoop` per hot-path
variant (``reference``, ``trimmed``, ``folded``: :mod:`rtc.daemon.loop`), each on its own streams; they run in
alternating blocks of frames (the order rotating per block), so the load of this shared machine falls on every
variant alike. Reported per engine and variant, from the loop's own stage ring (:mod:`rtc.daemon.timing`):
median and p99 of ``wake``, ``preprocess``, ``inference``, ``control``, ``post`` and of the per-frame sums
``pre+control+post``, ``wake+pre+control+post`` (in process ``wake`` is the end of the camera's write and the
reader's copy, which the zero-copy read moves into ``preprocess``: compare this sum too) and ``busy`` (pre +
inference + control + post), and ``ratio`` = median pre+control+post / the reference's. The
control and post stages of the CNN case against the linear case show what inference leaves in the caches.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from rtc.bench.machine import describe, header_lines
from rtc.paths import CONFIGS_DIR, MODELS_DIR

__all__ = ["main", "sim_frames", "run_engine", "CASES"]

CASES = {  # engine -> (shipped config, engine file, modulated frames)
    "cnn": ("small_cnn.toml", "small_cnn_fp32.onnx", False),
    "linear": ("small_linear.toml", "small_linear_mod.npz", True),
    "linear_unmod": ("small_linear.toml", "small_linear_unmod.npz", False),
}
STAGE_KEYS = ("wake", "preprocess", "inference", "control", "post")


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rtc bench hotpath", description="Per-frame CPU cost of the daemon's frame (pre + control + post), "
        "reference versus trimmed hot path, interleaved in one process on realistic simulator frames.",
        epilog="environment: MILK_SHM_DIR is replaced by a private temporary directory for the benchmark.")
    p.add_argument("--frames", type=int, default=5000, help="measured frames per engine and variant (default 5000)")
    p.add_argument("--warmup", type=int, default=300, help="frames per loop before the measurement (default 300)")
    p.add_argument("--block", type=int, default=250, help="frames per interleaved block (default 250)")
    p.add_argument("--engines", default="cnn,linear", help=f"cases, comma-separated: {', '.join(CASES)}")
    p.add_argument("--variants", default="reference,trimmed,folded", help="hot paths (default: all three)")
    p.add_argument("--sim-frames", type=int, default=50, help="distinct simulator frames, cycled, even (default 50)")
    p.add_argument("--rms-nm", type=float, default=20.0, help="rms per mode of the frames' wavefronts (default 20)")
    p.add_argument("--magnitude", type=float, default=5.0, help="star magnitude of the frames (default 5)")
    p.add_argument("--json", type=Path, help="write the results (one object per engine x variant) to this file")
    return p


def sim_frames(modulated: bool, n: int, rms_nm: float, magnitude: float, seed: int = 0) -> list[np.ndarray]:
    """``n`` raw (48, 48) float32 frames of the small simulator: random modal wavefronts, noisy camera.

    In pairs of opposite wavefronts (``c``, ``-c``): cycled through a closed loop, the integrator stays bounded
    (independent frames would make it a random walk, which the divergence interlock rightly trips on).
    """
    from rtc.offline.datagen import sim_bench
    from rtc.offline.sensing import SimSensor

    sensor = SimSensor(sim_bench("small", seed=seed), modulated)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range((n + 1) // 2):
        c = rng.normal(0.0, rms_nm, sensor.n_modes)
        out += [sensor.raw_frame(c, magnitude, rng), sensor.raw_frame(-c, magnitude, rng)]
    return out[:n]


def bench_loop(case: str, variant: str, workdir: Path, ring: int):
    from rtc.daemon.config import load_loop_config
    from rtc.daemon.loop import RtcLoop

    config, model, _ = CASES[case]
    tag = f"{case}_{variant}"
    over = {
        "name": f"hp_{tag}", "input": {"stream": f"cam_{tag}"}, "dm": {"prefix": f"dm_{tag}"},
        "engine": {"path": str(MODELS_DIR / model), **({"precision": "fp32"} if model.endswith(".onnx") else {})},
        "controller": {"loop_on_at_start": True},
        "control": {"endpoint": f"ipc://{workdir}/ctl_{tag}", "telemetry_endpoint": f"ipc://{workdir}/tel_{tag}",
                    "stats_ring": ring},
    }
    cfg = load_loop_config(CONFIGS_DIR / config, over)
    return RtcLoop(cfg, hotpath=variant)


def _stats(v: np.ndarray) -> dict:
    us = v.astype(np.float64) * 1e-3
    return {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99))}


def run_engine(case: str, variants: list[str], frames: int, warmup: int, block: int, images: list,
               workdir: Path) -> list[dict]:
    """Run one engine's variants interleaved; one result row per variant."""
    from rtc.daemon.rtsettings import gc_off, gc_on
    from streams import Stream

    loops = [bench_loop(case, v, workdir, frames + warmup) for v in variants]
    cams = []
    try:
        for lp in loops:
            cams.append(Stream.create(lp.cfg.input.stream, images[0].shape, np.float32))
            lp.open_streams()
            lp.controller.loop_on()
        n_img = len(images)
        gc_off()
        for lp, cam in zip(loops, cams):
            for k in range(warmup):
                cam.write(images[k % n_img])
                lp.step()
        start = [lp.timer.frames for lp in loops]
        done, b = 0, 0
        while done < frames:
            n = min(block, frames - done)
            order = list(range(len(loops)))
            order = order[b % len(order):] + order[:b % len(order)]
            for j in order:
                lp, cam = loops[j], cams[j]
                for k in range(done, done + n):
                    cam.write(images[k % n_img])
                    lp.step()
            done += n
            b += 1
        gc_on()
        rows = []
        base = None
        for v, lp, s0 in zip(variants, loops, start):
            ring = lp.timer.ring[:, s0:lp.timer.frames]
            idx = {k: i for i, k in enumerate(("wake", "preprocess", "inference", "control", "post", "aux"))}
            st = {k: ring[idx[k]] for k in STAGE_KEYS}
            pcp = st["preprocess"] + st["control"] + st["post"]
            row = {"engine": case, "variant": v, "frames": int(ring.shape[1]),
                   "stages": {k: _stats(x) for k, x in st.items()},
                   "pre+control+post": _stats(pcp), "wake+pre+control+post": _stats(pcp + st["wake"]),
                   "busy": _stats(pcp + st["inference"]),
                   "last_trip": lp.last_trip, "errors": lp.errors, "loop_closed": lp.controller.closed,
                   "overwrites": getattr(lp.waiter.reader, "overwrites", 0),
                   "model": str(lp.cfg.engine.path), "precision_executed": lp.engine.precision_executed}
            if v == "reference":
                base = row["pre+control+post"]["median_us"]
            rows.append(row)
        for row in rows:
            row["ratio"] = row["pre+control+post"]["median_us"] / base if base else None
        return rows
    finally:
        gc_on()
        for lp in loops:
            lp.shutdown()
        for cam in cams:
            cam.close()


def _print(rows: list[dict]) -> None:
    head = (f"{'engine':<13}{'variant':<10}{'wake':>11}{'pre':>11}{'inference':>13}{'control':>11}{'post':>11}"
            f"{'pre+ctl+post':>14}{'wake+..post':>13}{'busy':>13}{'ratio':>7}  trip")
    print(head)
    print("  (median / p99, µs)")

    def mp(d: dict) -> str:
        return f"{d['median_us']:.1f}/{d['p99_us']:.0f}"

    for r in rows:
        s = r["stages"]
        ratio = f"{r['ratio']:.2f}" if r["ratio"] is not None else "-"
        print(f"{r['engine']:<13}{r['variant']:<10}{mp(s['wake']):>11}{mp(s['preprocess']):>11}"
              f"{mp(s['inference']):>13}{mp(s['control']):>11}{mp(s['post']):>11}{mp(r['pre+control+post']):>14}"
              f"{mp(r['wake+pre+control+post']):>13}{mp(r['busy']):>13}{ratio:>7}  {r['last_trip'] or 'none'}")


def main(argv: list[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    cases = [c.strip() for c in args.engines.split(",") if c.strip()]
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    from rtc.daemon.loop import HOTPATHS

    bad = [c for c in cases if c not in CASES] + [v for v in variants if v not in HOTPATHS]
    if bad or not cases or not variants:
        print(f"rtc bench hotpath: unknown case/variant {', '.join(bad) or '(none given)'} (cases: "
              f"{', '.join(CASES)}; variants: {', '.join(HOTPATHS)})", file=sys.stderr)
        return 2
    if "reference" in variants:
        variants.remove("reference")
    variants.insert(0, "reference")  # the baseline of the ratio, always run
    info = describe("onnxruntime")
    load0 = os.getloadavg()
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="rtc_hotpath_") as tmp:
        work = Path(tmp)
        shm = work / "shm"
        shm.mkdir()
        os.environ["MILK_SHM_DIR"] = str(shm)
        for case in cases:
            print(f"{case}: {args.sim_frames} simulator frames, {len(variants)} variants x {args.frames} frames "
                  f"in blocks of {args.block} ...", file=sys.stderr, flush=True)
            images = sim_frames(CASES[case][2], args.sim_frames, args.rms_nm, args.magnitude)
            rows += run_engine(case, variants, args.frames, args.warmup, args.block, images, work)
    load1 = os.getloadavg()
    for line in header_lines(info):
        print(line)
    print(f"settings: in-process, {args.frames} frames per variant, blocks of {args.block}, {args.sim_frames} sim "
          f"frames ({args.rms_nm:g} nm rms/mode, mag {args.magnitude:g}); load avg 1 min {load0[0]:.2f} -> "
          f"{load1[0]:.2f}")
    _print(rows)
    if args.json:
        settings = {k: v for k, v in vars(args).items() if k != "json"}
        for r in rows:
            r.update({"machine": info, "settings": settings, "loadavg_1min": [load0[0], load1[0]]})
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
