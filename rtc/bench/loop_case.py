"""One case of ``rtc bench loop``: a shipped loop config, a camera process at a fixed cadence, every frame accounted.

Where it sits: under :mod:`rtc.bench.loop` (the command: options, tables, histogram) and
:mod:`rtc.bench.peer` (our side of the peer comparison). A case is a :class:`LoopCase`; :func:`run_case` runs
:class:`rtc.daemon.loop.RtcLoop` as ``rtc run`` drives it (control/telemetry thread running, real-time settings
applied where permitted) against a camera process (``spawn``) that posts the engine's flat-wavefront reference
frames with photon noise; :func:`run_in_process` runs the same loop with the camera in the loop's thread.

Stream directory: each case gets a fresh folder, handed explicitly to the camera process (an argument: a
multiprocessing child has no ``env=``; it sets its own ``MILK_SHM_DIR`` before it makes a stream) and to this
process's streams through :func:`stream_dir` (see there why, and how, the benchmark's environment is left as it
was).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from rtc.bench.synthetic import paced
from rtc.paths import CONFIGS_DIR
from streams import CLOCK_ISIO

__all__ = ["LoopCase", "SHIPPED", "WAIT_MODES", "DEFAULT_SPIN_US", "bench_overrides", "camera_frames", "fresh_dir",
           "load_loop", "run_case", "run_in_process", "spin_for", "stream_dir", "wait_mode_of"]

SHIPPED = {"cnn": CONFIGS_DIR / "small_cnn.toml", "linear": CONFIGS_DIR / "small_linear.toml",
           "magaox-cnn": CONFIGS_DIR / "magaox_cnn.toml", "magaox-linear": CONFIGS_DIR / "magaox_linear.toml"}
_clock_ns = time.clock_gettime_ns

WAIT_MODES = ("semaphore", "spin", "poll")
DEFAULT_SPIN_US = 100.0
"""The spin of the "spin" wait mode when --spin-us is 0."""


@dataclass(frozen=True)
class LoopCase:
    """The settings of one case: shipped config ``SHIPPED[engine]`` at camera cadence ``rate_hz``.

    Attributes
    ----------
    engine : str
        ``cnn`` or ``linear`` (:data:`SHIPPED`).
    rate_hz : float
        Camera cadence (0 for the in-process case, which has no camera process).
    frames, warmup : int
        Measured frames, and frames posted before the measurement.
    loop_cpu, writer_cpu : int or None
        CPUs of the loop thread and of the camera process (None: not pinned).
    fifo : int
        SCHED_FIFO priority of the loop (0: off).
    spin_us : float
        ``input.spin_us`` of the loop (:func:`wait_mode_of`).
    telemetry_hz : float
        Telemetry PUB rate of the daemon.
    writer_spin_us : float
        The camera sleeps until this long before each frame, then spins.
    writer_fifo : int or None
        SCHED_FIFO priority of the camera (None: ``fifo``'s); only applied when it has a CPU of its own.
    model : str or None
        ONNX file or export directory instead of the config's ``engine.path``.
    """

    engine: str
    rate_hz: float
    frames: int
    warmup: int
    loop_cpu: int | None = None
    writer_cpu: int | None = None
    fifo: int = 0
    spin_us: float = 0.0
    telemetry_hz: float = 5.0
    writer_spin_us: float = 250.0
    writer_fifo: int | None = None
    model: str | None = None

    @classmethod
    def from_args(cls, args, engine: str, rate_hz: float, loop_cpu: int | None, writer_cpu: int | None,
                  spin_us: float | None = None) -> LoopCase:
        """The case of ``rtc bench loop``'s options (``args``) for one engine and cadence; ``--model`` applies
        to the CNN only; ``spin_us`` (default ``args.spin_us``) for a wait mode of its own."""
        return cls(engine, float(rate_hz), args.frames, args.warmup, loop_cpu, writer_cpu, args.fifo,
                   args.spin_us if spin_us is None else spin_us, args.telemetry_hz, args.writer_spin_us,
                   args.writer_fifo, args.model if engine == "cnn" else None)

    @property
    def camera_fifo(self) -> int:
        """The camera's SCHED_FIFO priority: a spinning FIFO writer must not share the loop's CPU (else 0)."""
        if self.writer_cpu == self.loop_cpu:
            return 0
        return self.fifo if self.writer_fifo is None else self.writer_fifo

    @property
    def wait_mode(self) -> str:
        return wait_mode_of(self.spin_us, self.rate_hz)


def bench_overrides(case: LoopCase, workdir: Path, tag: str) -> dict:
    """What the benchmark changes in a shipped config: names, sockets, loop on at start, CPU and scheduler."""
    over = {
        "name": "bench", "input": {"stream": "bcam", "spin_us": case.spin_us}, "dm": {"prefix": "bdm"},
        "controller": {"loop_on_at_start": True},
        "control": {"endpoint": f"ipc://{workdir}/ctl_{tag}", "telemetry_endpoint": f"ipc://{workdir}/tel_{tag}",
                    "telemetry_hz": case.telemetry_hz, "stats_ring": case.frames},
        "realtime": {"cpus": [] if case.loop_cpu is None else [case.loop_cpu], "sched_fifo_priority": case.fifo},
    }
    if case.model:
        over["engine"] = {"path": str(Path(case.model).resolve())}
    return over


def wait_mode_of(spin_us: float, rate_hz: float) -> str:
    """The waiter's mode for ``input.spin_us`` at this cadence (rtc/daemon/loop/waiter.py)."""
    if spin_us <= 0:
        return "semaphore"
    if rate_hz > 0 and spin_us * 1e-6 * rate_hz >= 1.0:
        return "poll"
    return f"spin{spin_us:g}"


def spin_for(mode: str, rate_hz: float, spin_us: float) -> float:
    """``input.spin_us`` that gives wait mode ``mode`` (:data:`WAIT_MODES`) at this cadence."""
    if mode == "semaphore":
        return 0.0
    if mode == "poll":
        return 1e6 / rate_hz
    return spin_us if spin_us > 0 else DEFAULT_SPIN_US


@contextmanager
def stream_dir(path: Path) -> Iterator[Path]:
    """This process's streams live in ``path`` inside the block; ``MILK_SHM_DIR`` is put back as it was after it.

    The streams package (and so the daemon's loop, its control server and the stream code of this module) learns
    its directory only from ``MILK_SHM_DIR``, read again at each create and open (``streams/_env.py``): there is
    no directory argument to hand it. So the variable is set for the case alone and restored in ``finally``;
    the camera process is started before the block (it inherits the caller's environment) and is given ``path``
    explicitly.
    """
    old = os.environ.get("MILK_SHM_DIR")
    os.environ["MILK_SHM_DIR"] = str(path)
    try:
        yield path
    finally:
        if old is None:
            os.environ.pop("MILK_SHM_DIR", None)
        else:
            os.environ["MILK_SHM_DIR"] = old


def _camera_writer(shm_dir: str, name: str, frames: list, rate_hz: float, n_frames: int, cpu: int | None,
                   fifo: int, ready, start, result, spin_us: float = 250.0) -> None:
    """Child process: create the camera stream in ``shm_dir`` and post ``n_frames`` on an absolute schedule."""
    os.environ["MILK_SHM_DIR"] = shm_dir  # this child's own environment, before any stream is made
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except OSError:
            pass
        if fifo:  # only when pinned apart from the loop: a spinning FIFO writer must not share its CPU
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo))
            except OSError:
                pass
    from rtc.daemon.process.realtime import set_timer_slack
    from streams import Stream

    set_timer_slack(1)  # its sleeps end on time (a normal thread's may end 50 µs late)
    s = Stream.create(name, frames[0].shape, np.float32)
    ready.set()
    start.wait(60)
    late = 0
    n = len(frames)
    for k, is_late in paced(n_frames, rate_hz, spin_us):
        late += is_late
        s.write(frames[k % n])
    result.put({"late_posts": late, "posted": n_frames})
    time.sleep(0.5)
    s.close()


class _Accounting:
    """Called at every frame boundary: warm-up cut, secondary-write times, frame accounting, stop condition."""

    def __init__(self, loop, warmup: int, frames: int, posted: int, progress: str = "") -> None:
        self.loop, self.warmup, self.posted, self.progress = loop, warmup, posted, progress
        self.secondary = np.zeros(frames + 16, np.int64)
        self.n = 0
        self.measuring = warmup == 0
        self.warm_cnt0 = 0  # frames 1..warm_cnt0 belong to the warm-up
        self.missed0 = self.errors0 = self.trips0 = 0
        self._frames = 0
        self._step = max(1, frames // 10)
        self.writer_done = False
        self.missed_end = self.last_read = 0

    def __call__(self) -> None:
        t_end = _clock_ns(CLOCK_ISIO)
        lp = self.loop
        t = lp.timer
        new = t.frames != self._frames
        self._frames = t.frames
        if new and self.measuring and self.n < self.secondary.size:
            self.secondary[self.n] = t_end - lp.streams["dm"].times()[1]  # DM post -> end of this step
            self.n += 1
        if not self.measuring and lp.last_cnt0 >= self.warmup:
            self.measuring = True
            self.warm_cnt0 = lp.last_cnt0
            self.missed0, self.errors0, self.trips0 = lp.reader.missed_frames, lp.errors, lp.safety.trip_count
            t.reset()
            self._frames = 0
            return
        if self.measuring and new and self.progress and t.frames % self._step == 0:
            print(f"  {self.progress}: {t.frames} frames", file=sys.stderr, flush=True)
        if lp.last_cnt0 >= self.posted or (t.timeouts and (self.measuring or self.writer_done)):
            lp.stop_requested = True

    def finish(self) -> None:
        """Take the reader's counters (before the loop shuts down and closes it)."""
        r = self.loop.reader
        self.missed_end, self.last_read = r.missed_frames, r.last_cnt0

    def row(self, case: str, rate_hz: float, engine_name: str, cfg, overrides: dict, late: int) -> dict:
        """The result row of a finished case (µs), from the loop's own stage ring and this accounting."""
        lp = self.loop
        t = lp.timer
        seen = int(t.frames)
        missed = int(self.missed_end - self.missed0)
        errors = int(lp.errors - self.errors0)
        unread = int(self.posted - max(self.last_read, self.warm_cnt0))
        tot, inf = t.window("total"), t.window("inference")
        k = min(tot.size, self.n)
        to_post = tot - inf
        overhead = to_post[:k] + self.secondary[:k]
        st = t.statistics()

        def q(v: np.ndarray, p: float) -> float:
            return float(np.percentile(v, p) / 1e3) if v.size else 0.0

        row = {
            "case": case, "rate_hz": rate_hz, "engine": engine_name, "config": str(SHIPPED[engine_name]),
            "overrides": overrides, "safety": bool(cfg.safety.enabled), "spin_us": cfg.input.spin_us,
            "posted": int(self.posted), "warmup_frames": int(self.warm_cnt0), "frames": seen,
            "missed_frames": missed, "errors": errors, "unread": unread,
            # whose each late frame was (rtc.daemon.loop.attribution): the machine's or the loop's own
            "late_machine": st.late.get("late_machine", 0), "late_loop": st.late.get("late_loop", 0),
            "missed_machine": st.late.get("missed_machine", 0), "missed_loop": st.late.get("missed_loop", 0),
            "late_reasons": st.late.get("reasons", {}), "missed_reasons": st.late.get("missed_reasons", {}),
            "accounted": self.warm_cnt0 + seen + missed + errors + unread == self.posted,
            "trips": int(lp.safety.trip_count - self.trips0), "last_trip": lp.last_trip,
            "median_us": st.stages["total"].median_us, "p99_us": st.stages["total"].p99_us,
            "p999_us": st.stages["total"].p999_us, "max_us": st.stages["total"].max_us,
            "inference_median_us": st.stages["inference"].median_us,
            "overhead_median_us": q(overhead, 50), "overhead_p99_us": q(overhead, 99),
            "overhead_to_post_median_us": q(to_post, 50),
            "secondary_median_us": q(self.secondary[:k], 50), "secondary_p99_us": q(self.secondary[:k], 99),
            "stages": {name: v.as_dict() for name, v in st.stages.items()},
            "writer_late_posts": late, "provider": getattr(lp.engine, "provider", "?"),
            "model": str(cfg.engine.path), "wait_mode": wait_mode_of(cfg.input.spin_us, rate_hz),
        }
        row["_total_us"] = tot / 1e3
        return row


def load_loop(engine_name: str, overrides: dict):
    """``(cfg, RtcLoop)`` of shipped config ``SHIPPED[engine_name]`` with ``overrides`` (streams not opened)."""
    from rtc.daemon.loop import RtcLoop
    from rtc.daemon.process.config import load_loop_config

    cfg = load_loop_config(SHIPPED[engine_name], overrides)
    return cfg, RtcLoop(cfg)


def camera_frames(loop) -> list:
    """The 32 frames the camera posts, cycled: the engine's flat-wavefront reference, 2e4 photons, photon noise."""
    from rtc.bench.synthetic import reference_frames

    return reference_frames(loop.pre.params.reference, 32, flux=2e4, seed=0)


def fresh_dir(workdir: Path, tag: str) -> Path:
    """A fresh stream folder for one case (a repeated case gets its own: ``_2``, ``_3``, ...)."""
    shm, n = workdir / f"shm_{tag}", 1
    while shm.exists():
        n += 1
        shm = workdir / f"shm_{tag}_{n}"
    shm.mkdir()
    return shm


def run_in_process(engine_name: str, frames: int, warmup: int, workdir: Path, model: str | None = None) -> dict:
    """Camera and loop in one thread (write a frame, step): the daemon's CPU cost without any wake-up.

    The same loop, streams and stages as :func:`run_case`; ``wake`` is then only the reader's copy (and the
    rest of the camera's write), so overhead here is the floor the cross-process cases start from.
    """
    from rtc.daemon.process.realtime import gc_off, gc_on
    from streams import Stream

    try:  # never busy at SCHED_FIFO (left by an earlier case): the kernel would throttle it 50 ms a second
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass
    tag = f"{engine_name}_inproc"
    case = LoopCase(engine_name, 0.0, frames, warmup, model=model)
    with stream_dir(fresh_dir(workdir, tag)):
        over = bench_overrides(case, workdir, tag)
        cfg, loop = load_loop(engine_name, over)
        images = camera_frames(loop)
        cam = Stream.create("bcam", images[0].shape, np.float32)
        acc = _Accounting(loop, warmup, frames, warmup + frames)
        try:
            loop.open_streams()
            loop.controller.loop_on()
            gc_off()
            for k in range(warmup + frames):
                cam.write(images[k & 31])
                loop.step()
                acc()
            acc.finish()
            return acc.row(f"{engine_name}@in-process", 0.0, engine_name, cfg, over, 0)
        finally:
            gc_on()
            loop.shutdown()
            cam.close()


def run_case(case: LoopCase, workdir: Path, *, tag: str | None = None, label: str = "") -> dict:
    """Run one case and return its result row (µs); the row also keeps the per-frame ``_total_us``,
    ``_modal_us`` (camera post -> modes out of the engine) and ``_dm_us``.

    ``tag`` names the case's stream folder and sockets in ``workdir`` (default ``<engine>_<rate>``); ``label``
    prefixes its progress lines.
    """
    from rtc.daemon.control.server import ControlServer
    from rtc.daemon.process.realtime import apply_realtime, gc_on

    tag = tag or f"{case.engine}_{int(case.rate_hz)}"
    shm = fresh_dir(workdir, tag)
    over = bench_overrides(case, workdir, tag)
    cfg, loop = load_loop(case.engine, over)  # no stream yet: they are opened in stream_dir below
    ctx = mp.get_context("spawn")
    ready, start, result = ctx.Event(), ctx.Event(), ctx.Queue()
    total = case.frames + case.warmup
    writer = ctx.Process(target=_camera_writer, args=(str(shm), "bcam", camera_frames(loop), case.rate_hz, total,
                                                      case.writer_cpu, case.camera_fifo, ready, start, result,
                                                      case.writer_spin_us), daemon=True)
    writer.start()  # with this process's environment as the caller left it; the folder is its argument
    if not ready.wait(60):
        writer.kill()
        raise RuntimeError("camera writer did not start")
    with stream_dir(shm):
        loop.open_streams()
        server = ControlServer(loop, cfg.control.endpoint, cfg.control.telemetry_endpoint)
        server.start()
        apply_realtime(cfg.realtime)
        acc = _Accounting(loop, case.warmup, case.frames, total, f"{label}{case.engine} @ {case.rate_hz:g} Hz")

        def boundary() -> None:
            if loop.timer.timeouts and not writer.is_alive():
                acc.writer_done = True
            acc()

        start.set()
        try:
            loop.run(on_boundary=boundary)
        finally:
            gc_on()
            server.stop()
            try:
                late = result.get(timeout=10)["late_posts"]
            except queue.Empty:
                late = -1
            writer.join(10)
            acc.finish()
            loop.shutdown()
    row = acc.row(f"{case.engine}@{case.rate_hz:g}Hz/{case.wait_mode}", case.rate_hz, case.engine, cfg, over, late)
    tm = loop.timer
    row["_modal_us"] = (tm.window("wake") + tm.window("preprocess") + tm.window("inference")) / 1e3
    row["_dm_us"] = tm.window("total") / 1e3
    return row
