"""The `rtc sim` process: the simulated bench on ImageStreamIO streams.

Top of the simulator: a :class:`~sim_hw.timeline.Timeline` (physics in simulated time) driven by one of two
clocks, writing the camera, science and truth streams and reading the DM stream it applies.

Streams (names from the config's ``[streams]``):

- camera ``camwfs``  (2P, 2P) float32 raw frames; keywords ``frame``, ``t_sim_s``, ``magnitude``, ``sensor``,
  ``modulation``, ``photons``, ``frame_rate_hz``, ``camera``, ``config``
- DM ``dm00disp``    (n_act, n_act) float32, um of surface; opened if present (created flat if missing), read
  across restarts of its writer (:mod:`sim_hw.dmlink`)
- science ``camsci`` (image_px, image_px) float32 PSF (unaberrated peak = 1), every ``science.decimation``
  frames; keywords ``frame``, ``strehl`` (instantaneous, peak), ``strehl_long`` (long exposure, on axis),
  ``strehl_long_pk`` (long exposure, peak wherever it falls), ``resid_rms_nm``, ``lambda_nm``
- truth ``simtruth`` (n_modes,) float32 true modal coefficients (nm) of the residual, every frame; keywords
  ``frame``, ``resid_rms_nm``

Restarts: the output streams are reused when a stream of the same shape is there (left by an earlier run, killed
or not), so a running daemon's and recorder's readers stay attached; the simulator becomes their writer and
says so once when the previous writer is dead. Everything the config can get wrong is checked before any
stream is made.

Clocks: ``lockstep`` posts frame k, waits for the DM stream's next update (at most ``timing.dm_timeout_s``, then
carries on with the last command and counts a timeout) and schedules that command ``loop_delay_frames`` after
the centre of exposure k; ``realtime`` posts frames on the wall-clock cadence and applies whatever command is
newest at each frame start, counting overruns; when it falls more than a frame behind it warns (at most every
:data:`BEHIND_WARN_S`) and restarts its cadence from now, as a camera drops frames, instead of posting a burst.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from streams import Stream, StreamResizedError

from .dmlink import DmLink
from .simbench import build_bench
from .timeline import Timeline

__all__ = ["SimProcess", "RunStats"]

log = logging.getLogger(__name__)
_SLICE_S = 0.1   # longest uninterrupted wait, so a stop request is noticed quickly
_RENEW_S = 1.0   # how often the output streams are checked for removal or replacement
BEHIND_WARN_S = 10.0  # the realtime clock's "falling behind" warning, at most this often


@dataclass(frozen=True)
class RunStats:
    """Summary of one run of the simulated bench."""

    frames: int
    """Camera frames posted."""
    dm_updates: int
    """DM stream updates applied."""
    dm_timeouts: int
    """Lockstep frames that went on without a DM update (waited ``dm_timeout_s``)."""
    overruns: int
    """Realtime frames posted after their deadline."""
    late_commands: int
    """Commands that arrived after their application time (applied at the next sub-step)."""
    wall_s: float
    """Wall-clock duration of the run."""
    sim_s: float
    """Simulated time covered."""
    dm_problems: int = 0
    """Incidents on the DM stream (writer died mid-write, file truncated or removed, ...), each survived."""


class SimProcess:
    """Run the simulated bench on streams.

    Parameters
    ----------
    cfg : SimConfig
        Validated configuration.
    clock : {'lockstep', 'realtime'}
    seed : int, optional
        Overrides ``cfg.seed`` (screens and camera noise).
    modulated : bool, optional
        Overrides ``cfg.wfs.modulated``.
    magnitude : float, optional
        Overrides ``cfg.photons.magnitude``.
    truth : bool
        Write the ``simtruth`` stream (needs the modal basis; built once, then cached).
    wait_reader_s : float
        Before the first frame, wait up to this long for readers on the camera stream (0: do not wait).
    wait_readers : int
        How many camera readers to wait for (e.g. 2: the daemon and a recorder, so neither misses frame 0).
    settle : int
        The science camera's long exposure (and its Strehl, residual terms and pointing) starts at this frame:
        the loop's convergence is left out (:meth:`summary`).
    """

    def __init__(self, cfg, *, clock: str = "lockstep", seed: int | None = None, modulated: bool | None = None,
                 magnitude: float | None = None, truth: bool = True, wait_reader_s: float = 0.0,
                 wait_readers: int = 1, settle: int = 0):
        if clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock must be 'lockstep' or 'realtime', got {clock!r}")
        if magnitude is not None:
            cfg = _replace(cfg, "photons", magnitude=float(magnitude))
        self.cfg = cfg
        self.clock = clock
        self.modulated = cfg.wfs.modulated if modulated is None else bool(modulated)
        self.bench = build_bench(cfg, seed)
        # everything that can fail on the config, before any stream exists
        self.bench.wfs(self.modulated)
        if truth:
            _ = self.bench.modes  # conftree.ConfigError when the DM cannot make modes.n_modes modes
        self.truth = truth
        self.wait_reader_s = wait_reader_s
        self.wait_readers = max(1, int(wait_readers))
        self.settle = max(0, int(settle))
        self.stop_requested = False
        self._streams: list[Stream] = []

    def request_stop(self, *_args) -> None:
        """Ask the loop to end after the current frame (signal-handler safe)."""
        self.stop_requested = True

    # ------------------------------------------------------------------ streams
    def _create_outputs(self, wfs, exist_ok: str = "reuse"):
        """Camera, science and truth streams (truth None without ``truth``)."""
        outs = tuple(self._make(key, wfs, exist_ok) for key in ("camera", "science", "truth"))
        self._streams += [s for s in outs if s is not None]
        return outs

    def _make(self, key: str, wfs, exist_ok: str = "reuse") -> Stream | None:
        # "reuse": a leftover of the same shape is taken over, so readers of a daemon that outlived us stay attached
        st, cfg = self.cfg.streams, self.cfg
        if key == "camera":
            s = Stream.create(st.camera, wfs.frame_shape, np.float32, nb_keywords=16, cbsize=st.camera_cbsize,
                              exist_ok=exist_ok)
            kw = {"magnitude": float(cfg.photons.magnitude),
                  "sensor": "modulated" if self.modulated else "unmodulated", "modulation": float(wfs.modulation),
                  "photons": float(wfs.photons), "frame_rate_hz": float(cfg.timing.frame_rate_hz),
                  "camera": cfg.camera.model, "config": cfg.name[:15], "frame": 0, "t_sim_s": 0.0}
        elif key == "science":
            s = Stream.create(st.science, (self.bench.science.image_px,) * 2, np.float32, nb_keywords=8,
                              exist_ok=exist_ok)
            kw = {"frame": 0, "strehl": 0.0, "strehl_long": 0.0, "strehl_long_pk": 0.0, "resid_rms_nm": 0.0,
                  "lambda_nm": float(cfg.science.wavelength_nm)}
        else:
            if not self.truth:
                return None
            s = Stream.create(st.truth, (self.bench.modes.n_modes,), np.float32, nb_keywords=4, exist_ok=exist_ok)
            kw = {"frame": 0, "resid_rms_nm": 0.0}
        for k, v in kw.items():
            s.set_keyword(k, v)
        return s

    def _renew(self, wfs, outs: tuple, force: bool = False) -> tuple:
        """Make again any output stream someone removed or replaced (``force``: all, e.g. after a truncation)."""
        new = []
        for key, s in zip(("camera", "science", "truth"), outs):
            if s is not None and (force or s.replaced()):
                log.warning("stream %s was %s: making it again", s.name, "damaged" if force else "removed or replaced")
                self._streams.remove(s)
                s.close()
                s = self._make(key, wfs, "replace" if force else "reuse")
                self._streams.append(s)
            new.append(s)
        return tuple(new)

    # ------------------------------------------------------------------ the loop
    def run(self, frames: int | None = None, duration_s: float | None = None) -> RunStats:
        """Run until ``frames`` frames, ``duration_s`` of simulated time, or a stop request.

        Raises
        ------
        SimStreamError
            The DM stream exists with the wrong shape.
        """
        wfs = self.bench.wfs(self.modulated)
        t = self.cfg.timing
        if duration_s is not None:
            n_dur = int(round(duration_s * t.frame_rate_hz))
            frames = n_dur if frames is None else min(frames, n_dur)
        dm = DmLink(self.cfg.streams.dm, self.bench.dm.n_act)
        tl = Timeline(self.bench, self.modulated, command_um=dm.open())
        try:
            cam, sci, tru = self._create_outputs(wfs)
        except BaseException:
            dm.close()
            raise
        self._wait_for_reader(cam)
        dm_buf = np.empty((self.bench.dm.n_act,) * 2, np.float32)
        n_updates = n_timeouts = n_over = 0
        cam_cnt0_first = None
        last_status = last_renew = t0 = t_grid = time.monotonic()
        behind = _Behind(t.frame_rate_hz)
        waiting = _DmWait(self.cfg.streams.dm, self.cfg.streams.camera, t.dm_timeout_s)
        k = 0
        try:
            while not self.stop_requested and (frames is None or k < frames):
                if self.clock == "realtime" and dm.poll(dm_buf):
                    tl.submit_now(dm_buf)
                    n_updates += 1
                f = tl.next_frame()
                if self.clock == "realtime":
                    deadline = t_grid + (f.index + 1) * tl.frame_s
                    slack = deadline - time.monotonic()
                    if slack > 0:
                        time.sleep(slack)
                    else:
                        n_over += 1
                        if -slack > tl.frame_s:  # over a frame late: drop the backlog, like a camera
                            t_grid -= slack
                            behind.note(f.index, -slack)
                try:
                    cnt0 = self._post(f, cam, sci, tru)
                except StreamResizedError as exc:  # truncated under us: a new file, the readers reopen it
                    log.warning("%s", exc)
                    cam, sci, tru = self._renew(wfs, (cam, sci, tru), force=True)
                    cam_cnt0_first = None
                    cnt0 = self._post(f, cam, sci, tru)
                if cam_cnt0_first is None:
                    cam_cnt0_first = cnt0 - f.index
                k += 1
                if self.clock == "lockstep" and (frames is None or k < frames):
                    got = self._await_dm(dm, dm_buf, t.dm_timeout_s, cam.inode)
                    if got is None:
                        n_timeouts += 1
                        waiting.note(f.index, n_updates)
                    else:
                        waiting.answered()
                        # Trace the command to the camera frame that made it when the writer recorded it.
                        src = got - cam_cnt0_first if got > 0 else f.index
                        tl.submit(dm_buf, from_frame=min(src, f.index) if src >= 0 else f.index)
                        n_updates += 1
                now = time.monotonic()
                if now - last_renew >= _RENEW_S:
                    last_renew = now
                    renewed = self._renew(wfs, (cam, sci, tru))
                    if renewed[0] is not cam:
                        cam_cnt0_first = None
                    cam, sci, tru = renewed
                if now - last_status >= t.status_interval_s:
                    last_status = now
                    log.info("frame %d  t_sim %.3f s  %.1f frames/s  resid %.1f nm  dm updates %d  timeouts %d"
                             "  overruns %d%s", f.index, f.t_center_s, k / (now - t0), f.residual_rms_nm,
                             n_updates, n_timeouts, n_over, waiting.status())
        finally:
            dm.close()
            for s in self._streams:
                s.close()
            self._streams.clear()
        wall = time.monotonic() - t0
        return RunStats(k, n_updates, n_timeouts, n_over, tl.late_commands, wall, k * tl.frame_s, dm.incidents)

    def summary(self, stats: RunStats | None = None) -> dict:
        """The run in numbers: the science camera's long exposure from frame ``settle`` on
        (:meth:`~sim_hw.science.ScienceCamera.long_exposure_summary`: on-axis ``strehl_long``, ``strehl_long_peak``,
        pointing, tip-tilt and high-order medians), the conditions (config, seed, sensor, magnitude, r0, wind
        speeds, NCPA, misregistration, frame rate) and, with ``stats``, the run's counters."""
        from dataclasses import asdict

        c = self.cfg
        out = {"config": c.name, "seed": self.bench.seed, "sensor": "modulated" if self.modulated else "unmodulated",
               "magnitude": c.photons.magnitude, "r0_m": c.atmosphere.r0_m,
               "wind_speeds_m_s": list(c.atmosphere.wind_speeds_m_s), "frame_rate_hz": c.timing.frame_rate_hz,
               "ncpa_nm": c.science.ncpa_nm, "dm_shift_act": list(c.misregistration.dm_shift_act),
               "settle": self.settle, **self.bench.science.long_exposure_summary()}
        if stats is not None:
            out["run"] = asdict(stats)
        return out

    def _wait_for_reader(self, cam: Stream) -> None:
        end = time.monotonic() + self.wait_reader_s
        while (self.wait_reader_s > 0 and len(cam.reader_pids()) < self.wait_readers and time.monotonic() < end
               and not self.stop_requested):
            time.sleep(0.01)

    def _post(self, f, cam: Stream, sci: Stream, tru: Stream | None) -> int:
        cam.set_keyword("frame", f.index)
        cam.set_keyword("t_sim_s", float(f.t_center_s))
        cnt0 = cam.write(f.raw)
        science = self.bench.science
        if f.index == self.settle and self.settle:
            science.reset()  # the long exposure starts here
        publish = f.index % self.cfg.science.decimation == 0
        ncpa = self.bench.ncpa_opd_nm
        img, strehl = science.accumulate(f.residual_opd_nm if ncpa is None else f.residual_opd_nm + ncpa,
                                         with_strehl=publish)
        if publish:
            sci.set_keyword("frame", f.index)
            sci.set_keyword("strehl", strehl)
            sci.set_keyword("strehl_long", science.strehl_long)
            sci.set_keyword("strehl_long_pk", science.strehl_long_peak)
            sci.set_keyword("resid_rms_nm", f.residual_rms_nm)
            sci.write(img)
        if tru is not None:
            tru.set_keyword("frame", f.index)
            tru.set_keyword("resid_rms_nm", f.residual_rms_nm)
            tru.write(self.bench.modes.project(f.residual_opd_nm))
        return cnt0

    def _await_dm(self, dm: DmLink, buf: np.ndarray, timeout_s: float, cam_inode: int) -> int | None:
        """Wait for the next DM update; its trigger cnt0 on the camera stream (0 if unrecorded), None on timeout."""
        end = time.monotonic() + timeout_s
        while not self.stop_requested:
            left = end - time.monotonic()
            if left <= 0:
                return None
            fr = dm.read(buf, min(left, _SLICE_S))
            if fr is not None:
                return int(fr.trigger_cnt0) if fr.trigger_inode == cam_inode else 0
        return None


class _DmWait:
    """What the lockstep clock is waiting for, said once when it starts waiting and in every status line.

    In lockstep every camera frame waits (up to ``timing.dm_timeout_s``) for a DM command: alone, the simulator
    runs at one frame per timeout. That reads like a slow simulator unless it says what it waits for.
    """

    def __init__(self, dm: str, camera: str, timeout_s: float) -> None:
        self.dm, self.camera, self.timeout_s = dm, camera, timeout_s
        self.waiting = False

    def note(self, frame: int, updates: int) -> None:
        """No DM command came within the timeout after ``frame``."""
        if not self.waiting:
            self.waiting = True
            who = "no loop has answered yet" if updates == 0 else "the loop stopped answering"
            log.warning("lockstep: no update of DM stream %s within %g s after frame %d (%s): each frame waits "
                        "timing.dm_timeout_s for the loop (rtc run reading %s); carrying on with the last command",
                        self.dm, self.timeout_s, frame, who, self.camera)

    def answered(self) -> None:
        if self.waiting:
            self.waiting = False
            log.info("lockstep: the loop answers again on %s", self.dm)

    def status(self) -> str:
        return f"  (waiting {self.timeout_s:g} s per frame for a DM command on {self.dm}: is a loop running?)" \
            if self.waiting else ""


class _Behind:
    """The realtime clock's rate-limited warning that this machine cannot keep the frame rate."""

    def __init__(self, rate_hz: float) -> None:
        self.rate_hz = rate_hz
        self.events = 0
        self._since = 0
        self._worst_s = 0.0
        self._warned_at: float | None = None

    def note(self, frame: int, late_s: float) -> None:
        self.events += 1
        self._since += 1
        self._worst_s = max(self._worst_s, late_s)
        now = time.monotonic()
        if self._warned_at is None or now - self._warned_at >= BEHIND_WARN_S:
            log.warning("realtime clock behind: frame %d was %.1f ms late (%d time(s) over a frame late since the "
                        "last warning, worst %.1f ms); this machine cannot keep %g frames/s: lower "
                        "timing.frame_rate_hz or use --clock lockstep", frame, late_s * 1e3, self._since,
                        self._worst_s * 1e3, self.rate_hz)
            self._warned_at = now
            self._since = 0
            self._worst_s = 0.0


def _replace(cfg, section: str, **values):
    import dataclasses

    return dataclasses.replace(cfg, **{section: dataclasses.replace(getattr(cfg, section), **values)})
