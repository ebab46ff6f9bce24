"""``rtc demo``: the main job — close the loop on the simulated bench, CNN+unmodulated vs linear+modulated.

Chain: this orchestrator starts, per case, the control daemon (``rtc run``) and the simulated bench (``rtc sim
small --clock lockstep``) as separate processes talking only through ImageStreamIO streams in a private
``MILK_SHM_DIR``; it follows the science camera stream (``camsci``) for Strehl and residual RMS, asks the daemon
for its latency statistics over ZeroMQ, stops every process it started and writes the figures.

Both cases see the same turbulence (same seed). The open-loop Strehl of that turbulence is computed in-process
from the simulator's physics for comparison.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rtc.demo.procs import private_shm_dir, python_rtc, stop_process, wait_for_file
from rtc.paths import SOURCE_ROOT

__all__ = ["Case", "CaseResult", "run_case", "open_loop_reference"]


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


def run_case(case: Case, *, frames: int, seed: int, magnitude: float, out: Path, timeout: float,
             record: bool = False) -> CaseResult:
    """Run one closed-loop case in a private stream directory; every process it starts is stopped.

    With ``record``, ``rtc record`` writes the session to ``out/<label>/session`` (for :mod:`rtc.demo.hil`).
    """
    from rtc.daemon.protocol import request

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
        sim = subprocess.Popen(python_rtc(*sim_args), env=env, stdout=slog, stderr=subprocess.STDOUT, cwd=SOURCE_ROOT)
        daemon = None
        try:
            wait_for_file(shm / "camwfs.im.shm", sim, 120)
            daemon = subprocess.Popen(python_rtc("run", str(cfg)), env=env, stdout=dlog, stderr=subprocess.STDOUT,
                                      cwd=SOURCE_ROOT)
            if record:
                from rtc.demo.hil import recorder_command

                session = case_dir / "session"
                shutil.rmtree(session, ignore_errors=True)
                recorder = subprocess.Popen(recorder_command(session, telemetry), env=env, stdout=rlog,
                                            stderr=subprocess.STDOUT, cwd=SOURCE_ROOT)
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
