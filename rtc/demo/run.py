"""``rtc demo``'s cases: close the loop on the simulated bench, one system at a time, as separate processes.

Chain: per case, :func:`run_case` writes the case's loop config (its shipped TOML with the demo's overrides,
:mod:`rtc.demo.cases`), starts the simulated bench (``rtc sim CONFIG --clock lockstep``) and the control daemon
(``rtc run``) in a private ``MILK_SHM_DIR``, follows the science camera stream (``camsci``) for Strehl,
residual rms and the long-exposure PSF, asks the daemon for its latency, status and trips over ZeroMQ, and stops
every process it started. A daemon that exits, or a run over its time limit, ends the case with the reason
instead of hanging the demo.

One long-exposure definition (:data:`LONG_EXPOSURE`): the mean of the science PSFs from the settle frame to the
end, its Strehl that mean at the optical axis (the cut-out's centre sample, PSFs normalised to the unaberrated
peak: on axis, as the simulator's own ``strehl_long``, so a pointing offset counts against it). The running curve
is the same mean taken up to each frame, so its last point *is* the table's value.

Every case sees the same turbulence and noise (same seed). The open-loop reference of that turbulence is computed
in-process from the simulator's physics (:func:`open_loop_reference`).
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

from rtc.demo.cases import Case, loop_overrides
from rtc.procs import private_shm_dir, python_rtc, stop_process, wait_for_file
from rtc.paths import SOURCE_ROOT

__all__ = ["CaseResult", "run_case", "open_loop_reference", "default_settle", "LONG_EXPOSURE", "on_axis"]

LONG_EXPOSURE = ("mean of the science-camera PSFs (1 every science.decimation frames) from the settle frame to "
                 "the end; Strehl = that mean PSF at the optical axis (unaberrated peak = 1)")


def on_axis(psf: np.ndarray) -> float:
    """A science cut-out at the optical axis: its centre sample (:meth:`sim_hw.science.ScienceCamera.psf`)."""
    h = psf.shape[0] // 2
    return float(psf[h, h])


def default_settle(frames: int) -> int:
    """Frames left out of the statistics while the loop converges: the first quarter."""
    return frames // 4


@dataclass
class CaseResult:
    label: str
    settle: int = 0
    frames: list[int] = field(default_factory=list)          # science frames seen (camsci 'frame' keyword)
    strehl: list[float] = field(default_factory=list)        # instantaneous, at those frames
    resid_rms_nm: list[float] = field(default_factory=list)
    long_frames: list[int] = field(default_factory=list)     # settled frames: the running long exposure
    strehl_long: list[float] = field(default_factory=list)   # the mean PSF on axis up to each of them
    psf_sum: np.ndarray | None = None
    psf_count: int = 0
    science_missed: int = 0                                  # science frames the follower did not see
    latency: dict = field(default_factory=dict)
    daemon_status: dict = field(default_factory=dict)
    trips: list[dict] = field(default_factory=list)
    failure: str = ""                                        # why the case ended early ('' when it ran through)
    sim_returncode: int | None = None
    daemon_returncode: int | None = None
    loop_toml: Path | None = None
    wall_s: float = 0.0

    @property
    def long_psf(self) -> np.ndarray | None:
        """The long-exposure PSF (float64), or None before the settle frame."""
        return self.psf_sum / self.psf_count if self.psf_count else None


def _follow_science(stop: threading.Event, res: CaseResult) -> None:
    """Collect the simulator's science-camera keywords and the long-exposure PSF (from the settle frame)."""
    from streams import Stream, StreamError, WouldBlock

    deadline = time.monotonic() + 300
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

    def take(frame) -> None:
        kw = reader.stream.keywords
        n = int(kw.get("frame", 0))
        res.frames.append(n)
        res.strehl.append(float(kw.get("strehl", 0.0)))
        res.resid_rms_nm.append(float(kw.get("resid_rms_nm", 0.0)))
        if n >= res.settle:
            psf = np.asarray(frame.data, np.float64)
            res.psf_sum = psf.copy() if res.psf_sum is None else res.psf_sum + psf
            res.psf_count += 1
            res.long_frames.append(n)
            res.strehl_long.append(on_axis(res.psf_sum) / res.psf_count)

    while not stop.is_set():
        try:
            take(reader.read(timeout=0.2))
        except TimeoutError:
            continue
        except StreamError:
            break
    try:   # the bench has exited: its last science frame may still be unread
        take(reader.read_nowait())
    except (WouldBlock, StreamError):
        pass
    res.science_missed = reader.missed_frames
    reader.close()


def run_case(case: Case, *, frames: int, seed: int, magnitude: float, out: Path, timeout: float,
             record: bool = False, settle: int | None = None, quiet: bool = False) -> CaseResult:
    """Run one closed-loop case in a private stream directory; every process it starts is stopped.

    The case's loop config goes to ``out/<label>/loop.toml`` (with the private endpoints), logs next to it.
    With ``record``, ``rtc record`` writes the session to ``out/<label>/session`` (for :mod:`rtc.demo.hil`).
    A case that cannot go on (daemon exited, time limit) returns with ``failure`` set rather than raising;
    a bench that fails to start, or (with ``record``) a daemon that never answers, raises ``RuntimeError``.
    """
    from rtc.daemon.process.config import write_loop_config
    from rtc.client import request

    res = CaseResult(case.label, settle=default_settle(frames) if settle is None else settle)
    shm = private_shm_dir("rtc-demo-")
    env = {**os.environ, "MILK_SHM_DIR": str(shm), "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    saved_shm = os.environ.get("MILK_SHM_DIR")
    os.environ["MILK_SHM_DIR"] = str(shm)  # for this process's own stream reader
    case_dir = out / case.label
    case_dir.mkdir(parents=True, exist_ok=True)
    endpoint = f"ipc://{shm}/ctl.sock"
    telemetry = f"ipc://{shm}/telemetry.sock" if record else ""
    res.loop_toml = case_dir / "loop.toml"
    write_loop_config(case.shipped, res.loop_toml, loop_overrides(case, endpoint, telemetry))
    sim_args = ["sim", case.config, "--clock", "lockstep", "--seed", str(seed), "--magnitude", str(magnitude),
                "--frames", str(frames), "--wait-reader", "300", "--readers", "2" if record else "1", "--no-truth",
                "--modulated" if case.modulated else "--unmodulated"]
    t0 = time.monotonic()
    stop = threading.Event()
    follower = threading.Thread(target=_follow_science, args=(stop, res), daemon=True)
    recorder = daemon = None
    with open(case_dir / "daemon.log", "w") as dlog, open(case_dir / "sim.log", "w") as slog, \
            open(case_dir / "record.log", "w") as rlog:
        # the bench first (it creates the camera and DM streams and waits for its readers), then the daemon
        sim = subprocess.Popen(python_rtc(*sim_args), env=env, stdout=slog, stderr=subprocess.STDOUT, cwd=SOURCE_ROOT)
        try:
            wait_for_file(shm / "camwfs.im.shm", sim, 300)
            daemon = subprocess.Popen(python_rtc("run", str(res.loop_toml)), env=env, stdout=dlog,
                                      stderr=subprocess.STDOUT, cwd=SOURCE_ROOT)
            if record:
                from rtc.demo.hil import recorder_command

                # the recorder snapshots the daemon's state at its start (for rtc replay --check), so it starts
                # once the daemon answers; the bench waits for both readers before its first frame
                _wait_daemon(request, endpoint, daemon, 300)
                session = case_dir / "session"
                shutil.rmtree(session, ignore_errors=True)
                recorder = subprocess.Popen(recorder_command(session, telemetry, endpoint), env=env, stdout=rlog,
                                            stderr=subprocess.STDOUT, cwd=SOURCE_ROOT)
            follower.start()
            res.failure = _progress(case.label, sim, daemon, res, frames, timeout, quiet)
            if daemon.poll() is None:
                _ask_daemon(request, endpoint, res)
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
            if saved_shm is None:
                os.environ.pop("MILK_SHM_DIR", None)
            else:
                os.environ["MILK_SHM_DIR"] = saved_shm
    if res.failure.startswith("the daemon exited"):
        res.failure += _last_line(case_dir / "daemon.log")
    if not res.failure and res.sim_returncode != 0:
        res.failure = f"the simulated bench exited with code {res.sim_returncode} (see {case_dir / 'sim.log'})"
    res.wall_s = time.monotonic() - t0
    return res


def _last_line(log: Path) -> str:
    """': <the log's last line>' (what the process said before exiting), or ''."""
    try:
        lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return f": {lines[-1].strip()[:300]}" if lines else ""


def _wait_daemon(request, endpoint: str, daemon: subprocess.Popen, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while daemon.poll() is None and time.monotonic() < deadline:
        try:
            request(endpoint, {"cmd": "ping"}, timeout=2.0)
            return
        except TimeoutError:
            continue
    raise RuntimeError("the daemon exited before answering on its control endpoint" if daemon.poll() is not None
                       else f"the daemon did not answer on {endpoint} within {timeout:g} s")


def _ask_daemon(request, endpoint: str, res: CaseResult) -> None:
    try:
        res.latency = request(endpoint, {"cmd": "stats"}, timeout=10).get("stats", {})
        res.daemon_status = request(endpoint, {"cmd": "status"}, timeout=10)
        res.trips = list(request(endpoint, {"cmd": "trips"}, timeout=10).get("trips", []))
    except (TimeoutError, OSError, RuntimeError) as exc:
        print(f"  ({res.label}) the daemon did not answer: {exc}", file=sys.stderr)


def _progress(label: str, sim: subprocess.Popen, daemon: subprocess.Popen, res: CaseResult, frames: int,
              timeout: float, quiet: bool) -> str:
    """Wait for the bench to finish, printing progress; the reason the case ended early, or ''."""
    deadline = time.monotonic() + timeout
    last = 0.0
    first: tuple[float, int] | None = None   # (time, frame) of the first science frame: the rate excludes start-up
    while sim.poll() is None:
        now = time.monotonic()
        if first is None and res.frames:
            first = (now, res.frames[0])
        at = res.frames[-1] if res.frames else 0
        if daemon.poll() is not None:
            return f"the daemon exited with code {daemon.returncode} at frame ~{at}"
        if now > deadline:
            return f"time limit: {frames} frames not done in {timeout:g} s (at frame {at})"
        # the rate needs time since the first science frame (several can arrive before this loop first looks)
        if (not quiet and first is not None and now - last > 5.0 and res.frames[-1] > first[1]
                and now > first[0]):
            done = res.frames[-1] + 1
            rate = (done - 1 - first[1]) / (now - first[0])
            print(f"  {label}: frame {done:>6d}/{frames}  {rate:6.1f} frames/s  ETA {(frames - done) / rate:5.0f} s  "
                  f"Strehl {res.strehl[-1]:.3f}  residual {res.resid_rms_nm[-1]:7.1f} nm", file=sys.stderr, flush=True)
            last = now
        time.sleep(0.1)
    return ""


def open_loop_reference(config: str, frames: int, seed: int, settle: int | None = None) -> dict:
    """The same turbulence with no correction (in-process, the simulator's physics), at the science cadence.

    Also returns what the report needs from the simulator config: the science pixel scale in lambda/D, r0,
    the Cn2-weighted wind speed, the science wavelength and the frame rate.
    """
    from sim_hw import build_bench, load_sim_config
    from sim_hw.science import residual_rms_nm

    cfg = load_sim_config(config)
    bench = build_bench(cfg, seed)
    settle = default_settle(frames) if settle is None else settle
    dt = 1.0 / cfg.timing.frame_rate_hz
    sci = bench.science
    strehl, rms, ks = [], [], list(range(0, frames, cfg.science.decimation))
    psf_sum, n_long = None, 0
    for k in ks:
        opd = bench.atmosphere.opd_nm((k + 0.5) * dt)
        opd = opd - opd[bench.mask].mean()
        psf = sci.psf(opd).astype(np.float64)
        strehl.append(float(psf.max()))
        rms.append(residual_rms_nm(opd, bench.mask))
        if k >= settle:
            psf_sum = psf if psf_sum is None else psf_sum + psf
            n_long += 1
    atm = cfg.atmosphere
    c = np.asarray(atm.cn2_fractions, float)
    v = np.asarray(atm.wind_speeds_m_s, float) * atm.wind_scale
    return {"frames": ks, "strehl": strehl, "resid_rms_nm": rms,
            "strehl_long": on_axis(psf_sum) / n_long if n_long else None,
            "psf_long": psf_sum / n_long if n_long else None,
            "conditions": {"config": cfg.name, "r0_m": atm.r0_m, "r0_wavelength_nm": atm.r0_wavelength_nm,
                           "outer_scale_m": atm.outer_scale_m, "layers": len(c),
                           "wind_m_s": float((np.sum(c * v ** (5 / 3)) / np.sum(c)) ** 0.6),
                           "science_wavelength_nm": cfg.science.wavelength_nm,
                           "science_decimation": cfg.science.decimation,
                           "lambda_over_d_per_px": sci.n / sci.m, "frame_rate_hz": cfg.timing.frame_rate_hz,
                           "loop_delay_frames": cfg.timing.loop_delay_frames,
                           "wfs_wavelength_nm": cfg.wfs.wavelength_nm,
                           "modulation_lambda_over_d": cfg.wfs.modulation_lambda_over_d,
                           "modulation_method": cfg.wfs.modulation_method,
                           "n_modes": cfg.modes.n_modes, "n_act": cfg.dm.n_act}}
