"""``rtc demo``: the main job — close the loop on the simulated bench, CNN+unmodulated vs linear+modulated.

Chain: this orchestrator starts, per case, the control daemon (``rtc run``) and the simulated bench (``rtc sim
small --clock lockstep``) as separate processes talking only through ImageStreamIO streams in a private
``MILK_SHM_DIR``; it follows the science camera stream (``camsci``) for Strehl and residual RMS, asks the daemon
for its latency statistics over ZeroMQ, stops every process it started and writes the figures.

Both cases see the same turbulence (same seed). The open-loop Strehl of that turbulence is computed in-process
from the simulator's physics for comparison.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["main", "Case", "run_case"]

REPO = Path(__file__).resolve().parents[1]
MODELS = REPO / "engines" / "models"


@dataclass
class Case:
    """One closed-loop run: a sensor mode and the engine that reconstructs it."""

    label: str
    modulated: bool
    engine: Path
    gain: float
    leak: float = 0.01


@dataclass
class CaseResult:
    label: str
    frames: list[int] = field(default_factory=list)
    strehl: list[float] = field(default_factory=list)
    strehl_long: list[float] = field(default_factory=list)
    resid_rms_nm: list[float] = field(default_factory=list)
    psf_sum: np.ndarray | None = None
    psf_count: int = 0
    latency: dict = field(default_factory=dict)
    daemon_status: dict = field(default_factory=dict)
    sim_returncode: int | None = None
    daemon_returncode: int | None = None
    wall_s: float = 0.0


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rtc demo",
        description="Close the AO loop on the simulated small bench (lockstep): the shipped CNN on the "
                    "unmodulated pyramid, then the linear reconstructor on the modulated pyramid, same turbulence.",
        epilog="Writes summary.json, psf_*.npy/png and strehl_vs_time.png to --out. "
               "Environment: MILK_SHM_DIR is replaced by a private temporary directory for the run.")
    p.add_argument("--frames", type=int, default=3000, help="closed-loop frames per case (default 3000 = 1.5 s at 2 kHz)")
    p.add_argument("--seed", type=int, default=1, help="turbulence and noise seed (default 1)")
    p.add_argument("--magnitude", type=float, default=8.0, help="guide-star magnitude (default 8)")
    p.add_argument("--out", default="demo_out", help="output folder (default demo_out)")
    p.add_argument("--cnn", default=str(MODELS / "small_cnn_fp32.onnx"), help="CNN model for the unmodulated case")
    p.add_argument("--linear", default=str(MODELS / "small_linear_mod.npz"),
                   help="linear control matrix for the modulated case")
    p.add_argument("--gain-cnn", type=float, default=0.5, help="integrator gain, CNN case (default 0.5)")
    p.add_argument("--gain-linear", type=float, default=0.5, help="integrator gain, linear case (default 0.5)")
    p.add_argument("--only", choices=("cnn", "linear"), help="run one case only")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds allowed per case (default 600)")
    p.add_argument("--record", action="store_true",
                   help="record each case's session (rtc record) into OUT/<case>/session")
    p.add_argument("--hil", action="store_true",
                   help="record, then replay each session through a fresh daemon and check its outputs "
                        "(HIL regression; implies --record)")
    return p


def _python_rtc(*args: str) -> list[str]:
    return [sys.executable, "-m", "rtc.cli", *args]


def _write_m2c(path: Path, basis_id: str) -> None:
    """The small bench's mode-to-command matrix, as the daemon's dm.m2c file (µm surface per nm)."""
    from sim_hw import build_bench, load_sim_config

    bench = build_bench(load_sim_config("small"))
    np.savez(path, m2c=bench.modes.m2c.astype(np.float32), basis_id=np.array(basis_id))


def _engine_basis_id(path: Path) -> str:
    from engines import load_engine

    return load_engine(str(path), provider="cpu").metadata.basis_id


def _loop_config(path: Path, case: Case, m2c: Path, shm: Path, telemetry: str) -> tuple[Path, str]:
    endpoint = f"ipc://{shm}/ctl.sock"
    path.write_text(f"""# written by rtc demo for the {case.label} case
name = "aol0"
[input]
stream = "camwfs"
trigger_timeout_s = 5.0
open_timeout_s = 120.0
[engine]
path = "{case.engine}"
provider = "cpu"
threads = 1
[controller]
gain = {case.gain}
leak = {case.leak}
limit_nm = 1500.0
loop_on_at_start = true
[dm]
m2c = "{m2c}"
stroke_um = 1.75
on_exit = "flat"
[safety]
max_saturated = 200
trip_on_timeout = false
[control]
endpoint = "{endpoint}"
telemetry_endpoint = "{telemetry}"
""")
    return path, endpoint


def _follow_science(stop: threading.Event, res: CaseResult, settle_frames: int) -> None:
    """Collect the simulator's science-camera keywords and the long-exposure PSF (after settling)."""
    from streams import Stream, StreamError

    deadline = time.monotonic() + 120
    while not stop.is_set():
        try:
            reader = Stream.open("camsci").reader()
            break
        except StreamError:
            if time.monotonic() > deadline:
                return
            time.sleep(0.05)
    else:
        return
    while not stop.is_set():
        try:
            frame = reader.read(timeout=0.2)
        except TimeoutError:
            continue
        except StreamError:
            break
        kw = reader.stream.keywords
        n = int(kw.get("frame", 0))
        res.frames.append(n)
        res.strehl.append(float(kw.get("strehl", 0.0)))
        res.strehl_long.append(float(kw.get("strehl_long", 0.0)))
        res.resid_rms_nm.append(float(kw.get("resid_rms_nm", 0.0)))
        if n >= settle_frames:
            psf = np.asarray(frame.data, np.float64)
            res.psf_sum = psf.copy() if res.psf_sum is None else res.psf_sum + psf
            res.psf_count += 1
    reader.close()


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        if proc.poll() is not None:
            raise RuntimeError(f"{proc.args[3]} exited early with code {proc.returncode} (see its log)")
        if time.monotonic() > deadline:
            raise TimeoutError(f"{path.name} did not appear within {timeout:g} s")
        time.sleep(0.05)


def private_shm_dir(prefix: str) -> Path:
    """A fresh stream directory for one run, on tmpfs where there is one."""
    return Path(tempfile.mkdtemp(prefix=prefix, dir="/dev/shm" if Path("/dev/shm").is_dir() else None))


def stop_process(proc: subprocess.Popen, timeout: float = 20.0) -> int:
    """SIGTERM a process we started (it stops cleanly), SIGKILL it after ``timeout`` s; returns its exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def run_case(case: Case, *, frames: int, seed: int, magnitude: float, out: Path, timeout: float,
             record: bool = False) -> CaseResult:
    """Run one closed-loop case in a private stream directory; every process it starts is stopped.

    With ``record``, ``rtc record`` writes the session to ``out/<label>/session`` (for :mod:`rtc.demo_hil`).
    """
    from rtc.ctl import request

    res = CaseResult(case.label)
    shm = private_shm_dir("rtc-demo-")
    env = {**os.environ, "MILK_SHM_DIR": str(shm), "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    os.environ["MILK_SHM_DIR"] = str(shm)  # for this process's own stream reader
    case_dir = out / case.label
    case_dir.mkdir(parents=True, exist_ok=True)
    m2c = case_dir / "m2c.npz"
    _write_m2c(m2c, _engine_basis_id(case.engine))
    telemetry = f"ipc://{shm}/telemetry.sock" if record else ""
    cfg, endpoint = _loop_config(case_dir / "loop.toml", case, m2c, shm, telemetry)
    sim_args = ["sim", "small", "--clock", "lockstep", "--seed", str(seed), "--magnitude", str(magnitude),
                "--frames", str(frames), "--wait-reader", "120", "--readers", "2" if record else "1",
                "--modulated" if case.modulated else "--unmodulated"]
    t0 = time.monotonic()
    stop = threading.Event()
    follower = threading.Thread(target=_follow_science, args=(stop, res, frames // 3), daemon=True)
    recorder = None
    with open(case_dir / "daemon.log", "w") as dlog, open(case_dir / "sim.log", "w") as slog, \
            open(case_dir / "record.log", "w") as rlog:
        # the bench first (it creates the camera and DM streams and waits for a reader), then the daemon
        sim = subprocess.Popen(_python_rtc(*sim_args), env=env, stdout=slog, stderr=subprocess.STDOUT, cwd=REPO)
        daemon = None
        try:
            _wait_for(shm / "camwfs.im.shm", sim, 120)
            daemon = subprocess.Popen(_python_rtc("run", str(cfg)), env=env, stdout=dlog, stderr=subprocess.STDOUT,
                                      cwd=REPO)
            if record:
                from rtc.demo_hil import recorder_command

                session = case_dir / "session"
                shutil.rmtree(session, ignore_errors=True)
                recorder = subprocess.Popen(recorder_command(session, telemetry), env=env, stdout=rlog,
                                            stderr=subprocess.STDOUT, cwd=REPO)
            follower.start()
            _progress(case.label, sim, res, frames, timeout)
            try:
                res.latency = request(endpoint, {"cmd": "stats"}, timeout=10).get("stats", {})
                res.daemon_status = request(endpoint, {"cmd": "status"}, timeout=10)
            except TimeoutError as exc:
                print(f"  ({case.label}) daemon did not answer: {exc}", file=sys.stderr)
        finally:
            stop.set()
            res.sim_returncode = stop_process(sim)
            if recorder is not None:
                stop_process(recorder)
            if daemon is not None:
                res.daemon_returncode = stop_process(daemon)
            if follower.is_alive():
                follower.join(5)
            shutil.rmtree(shm, ignore_errors=True)
    res.wall_s = time.monotonic() - t0
    return res


def _progress(label: str, sim: subprocess.Popen, res: CaseResult, frames: int, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    last = 0.0
    while sim.poll() is None:
        if time.monotonic() > deadline:
            raise TimeoutError(f"{label}: the simulated bench did not finish {frames} frames in {timeout:g} s")
        now = time.monotonic()
        if now - last > 2.0 and res.frames:
            print(f"  {label}: frame {res.frames[-1]:>6d}/{frames}  Strehl {res.strehl[-1]:.3f}  "
                  f"residual {res.resid_rms_nm[-1]:6.1f} nm", file=sys.stderr, flush=True)
            last = now
        time.sleep(0.1)
    if sim.returncode != 0:
        raise RuntimeError(f"{label}: the simulated bench exited with code {sim.returncode} (see sim.log)")


def open_loop_reference(frames: int, seed: int, decimation: int = 10) -> dict:
    """Strehl and residual of the same turbulence with no correction (in-process, simulator physics)."""
    from sim_hw import build_bench, load_sim_config
    from sim_hw.science import residual_rms_nm

    bench = build_bench(load_sim_config("small"), seed)
    dt = 1.0 / bench.cfg.timing.frame_rate_hz
    strehl, rms = [], []
    for k in range(0, frames, decimation):
        opd = bench.atmosphere.opd_nm((k + 0.5) * dt)
        opd = opd - opd[bench.mask].mean()
        strehl.append(bench.science.strehl(opd))
        rms.append(residual_rms_nm(opd, bench.mask))
    return {"frames": list(range(0, frames, decimation)), "strehl": strehl, "resid_rms_nm": rms}


def _summarise(res: CaseResult, frames: int) -> dict:
    half = [i for i, f in enumerate(res.frames) if f >= frames // 3]
    pick = (lambda xs: [xs[i] for i in half]) if half else (lambda xs: xs)
    tot = res.latency.get("stages", {}).get("total", {}) if res.latency else {}
    inf = res.latency.get("stages", {}).get("inference", {}) if res.latency else {}
    peak = None
    if res.psf_sum is not None and res.psf_count:
        peak = float((res.psf_sum / res.psf_count).max())
    return {
        "case": res.label,
        "strehl_short_median": float(np.median(pick(res.strehl))) if res.strehl else None,
        "strehl_long_sim": res.strehl_long[-1] if res.strehl_long else None,
        "strehl_long_settled": peak,
        "resid_rms_nm_median": float(np.median(pick(res.resid_rms_nm))) if res.resid_rms_nm else None,
        "latency_median_us": tot.get("median_us"), "latency_p99_us": tot.get("p99_us"),
        "inference_median_us": inf.get("median_us"),
        "frames_processed": res.latency.get("frames") if res.latency else None,
        "missed_frames": res.latency.get("missed_frames") if res.latency else None,
        "wall_s": round(res.wall_s, 1),
    }


def _figures(out: Path, results: list[CaseResult], ol: dict) -> list[str]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return ["(matplotlib not installed: no PNG figures; pip install '.[plot]')"]
    written = []
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(ol["frames"], ol["strehl"], color="0.6", lw=1, label="open loop")
    for res, colour in zip(results, ("tab:blue", "tab:red", "tab:green")):
        ax.plot(res.frames, res.strehl, lw=1, color=colour, label=f"{res.label} (short exposure)")
        ax.plot(res.frames, res.strehl_long, lw=2, ls="--", color=colour, label=f"{res.label} (long exposure)")
    ax.set_xlabel("frame (2 kHz)")
    ax.set_ylabel("Strehl at 1.6 µm")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "strehl_vs_time.png", dpi=120)
    plt.close(fig)
    written.append(str(out / "strehl_vs_time.png"))
    psfs = [(r.label, r.psf_sum / r.psf_count) for r in results if r.psf_sum is not None and r.psf_count]
    if psfs:
        fig, axes = plt.subplots(1, len(psfs), figsize=(4 * len(psfs), 4), squeeze=False)
        for ax, (label, psf) in zip(axes[0], psfs):
            ax.imshow(np.log10(np.maximum(psf, 1e-5)), vmin=-4, vmax=0, cmap="inferno")
            ax.set_title(f"{label}: long exposure, peak {psf.max():.2f}")
            ax.axis("off")
        fig.tight_layout()
        fig.savefig(out / "psfs.png", dpi=120)
        plt.close(fig)
        written.append(str(out / "psfs.png"))
    return written


def _table(rows: list[dict], ol: dict) -> str:
    head = ("case", "Strehl short", "Strehl long", "resid nm", "frame->DM p50 us", "p99 us", "infer p50 us",
            "missed")
    lines = ["  ".join(f"{h:>16}" for h in head)]
    ol_s = float(np.median(ol["strehl"])) if ol["strehl"] else float("nan")
    ol_r = float(np.median(ol["resid_rms_nm"])) if ol["resid_rms_nm"] else float("nan")
    lines.append("  ".join(f"{v:>16}" for v in ("open loop", f"{ol_s:.3f}", "-", f"{ol_r:.1f}", "-", "-", "-", "-")))

    def fmt(v, spec):
        return "-" if v is None else format(v, spec)

    for r in rows:
        vals = (r["case"], fmt(r["strehl_short_median"], ".3f"), fmt(r["strehl_long_settled"], ".3f"),
                fmt(r["resid_rms_nm_median"], ".1f"), fmt(r["latency_median_us"], ".0f"),
                fmt(r["latency_p99_us"], ".0f"), fmt(r["inference_median_us"], ".0f"), fmt(r["missed_frames"], "d"))
        lines.append("  ".join(f"{v:>16}" for v in vals))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    cases = [Case("cnn-unmodulated", False, Path(args.cnn), args.gain_cnn),
             Case("linear-modulated", True, Path(args.linear), args.gain_linear)]
    if args.only:
        cases = [c for c in cases if c.label.startswith(args.only)]
    for c in cases:
        if not c.engine.exists():
            print(f"rtc demo: engine file {c.engine} not found (train it with `rtc train`)", file=sys.stderr)
            return 1
    print(f"rtc demo: small bench, lockstep 2 kHz, 1.5-frame delay, magnitude {args.magnitude:g}, seed {args.seed}, "
          f"{args.frames} frames per case", file=sys.stderr)
    results = []
    for case in cases:
        print(f"- {case.label}: engine {case.engine.name}, gain {case.gain:g}", file=sys.stderr)
        try:
            res = run_case(case, frames=args.frames, seed=args.seed, magnitude=args.magnitude, out=out,
                           timeout=args.timeout, record=args.record or args.hil)
        except (RuntimeError, TimeoutError) as exc:
            print(f"rtc demo: {case.label} failed: {exc} (logs in {out / case.label})", file=sys.stderr)
            return 1
        if res.psf_sum is not None and res.psf_count:
            np.save(out / f"psf_{case.label}.npy", (res.psf_sum / res.psf_count).astype(np.float32))
        results.append(res)
    ol = open_loop_reference(args.frames, args.seed)
    rows = [_summarise(r, args.frames) for r in results]
    figures = _figures(out, results, ol)
    summary = {"settings": {"config": "small", "clock": "lockstep", "frame_rate_hz": 2000, "loop_delay_frames": 1.5,
                            "magnitude": args.magnitude, "seed": args.seed, "frames": args.frames,
                            "science_wavelength_nm": 1600},
               "open_loop": {"strehl_median": float(np.median(ol["strehl"])),
                             "resid_rms_nm_median": float(np.median(ol["resid_rms_nm"]))},
               "cases": rows,
               "strehl_vs_time": {r.label: {"frames": r.frames, "strehl": r.strehl, "strehl_long": r.strehl_long,
                                            "resid_rms_nm": r.resid_rms_nm} for r in results}}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print()
    print(_table(rows, ol))
    print(f"\nStrehl short = median instantaneous Strehl after the first third; long = peak of the settled "
          f"long-exposure PSF; latency = camera frame post -> DM post inside the daemon.")
    print(f"wrote {out / 'summary.json'}" + "".join(f", {f}" for f in figures))
    if args.hil:
        return _hil(out, cases)
    return 0


def _hil(out: Path, cases: list[Case]) -> int:
    from rtc.demo_hil import hil_check

    ok = True
    for case in cases:
        case_dir = out / case.label
        for r in hil_check(case_dir / "session", case_dir / "loop.toml", case_dir):
            print(f"\nHIL {case.label} {r['stream']}:\n{r['text']}")
            ok = ok and r["returncode"] == 0
    return 0 if ok else 1
