"""Configuration tree of one control loop (``rtc run CONFIG.toml``), validated before anything runs.

Chain: TOML file -> :func:`load_loop_config` (conftree: unknown keys, types and bounds raise
``ConfigError`` naming the dotted key) -> :class:`LoopConfig` -> :class:`rtc.daemon.loop.RtcLoop`.
Relative file paths in the config are resolved against the config file's folder, then the working directory.
Examples: ``rtc/configs/small_cnn.toml``, ``rtc/configs/small_linear.toml``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import conftree
from conftree import bounds, choices, toml_value
from rtc.daemon.loop.modal_gains import ModalGainConfig
from rtc.daemon.loop.og_tracker import OgTrackingConfig
from rtc.daemon.loop.predictor import PredictorConfig

__all__ = ["InputConfig", "EngineConfig", "PreprocessConfig", "ControllerConfig", "DmConfig", "OutputsConfig",
           "SafetyConfig", "ControlConfig", "RealtimeConfig", "OgTrackingSection", "ModalGainsSection",
           "PredictorSection", "ShadowConfig", "HandoverConfig", "LoopConfig", "load_loop_config", "resolve_path",
           "write_loop_config", "PATH_KEYS", "endpoint_problem", "IPC_PATH_MAX"]


@dataclass(frozen=True)
class InputConfig:
    """The WFS stream the loop waits on."""

    stream: str = "camwfs"  # name of the WFS camera stream the loop reads (its shape per `kind`)
    kind: str = field(default="raw", metadata=choices("raw", "preprocessed"))  # raw (2P,2P) or (4,P,P) input
    # longest wait for a frame; a closed loop then opens if safety.trip_on_timeout
    trigger_timeout_s: float = field(default=0.5, metadata=bounds(0.001, 60.0))
    open_timeout_s: float = field(default=30.0, metadata=bounds(0.0, 3600.0))  # wait for the stream to appear
    # 0: wake on the semaphore only. >0: sleep until this long before the next frame is due (from the
    # measured period), then poll cnt0: a shorter, steadier wake than the kernel's (README: wait modes) for a
    # share of a core. >= the frame period: never sleep (poll all the time; one CPU at 100 %: not with
    # SCHED_FIFO, which the kernel throttles for 50 ms every second when a real-time task takes over 95 % of
    # a CPU). See rtc/daemon/loop/waiter.py.
    spin_us: float = field(default=0.0, metadata=bounds(0.0, 100000.0))
    # the wavefront sensor behind the stream: every model (startup, fallback, swap) must declare the same one
    # in its metadata ('sensor'). '': take it from the startup engine (then swaps must match it).
    sensor: str = field(default="", metadata=choices("", "unmodulated", "modulated"))


@dataclass(frozen=True)
class EngineConfig:
    """The reconstructor (``engines.load_engine``)."""

    # the startup model: an .onnx CNN, an .npz linear reconstructor or an `rtc export` folder (its
    # `model_<precision>.onnx`); required
    path: str = ""
    # auto (TensorRT -> CUDA -> CPU), tensorrt, cuda, cpu, a full ONNX Runtime provider name, or torch, torch-cuda,
    # torch-cuda:N, torch-cpu (engines.load_engine); also used for faint, fallback, swapped and shadow models
    provider: str = "auto"
    # auto, fp32, fp16 or int8. auto: what the file holds; of an export folder, fp16 on a GPU and fp32 on the CPU;
    # on the CPU an X_fp32.onnx with an accurate X_int8.onnx sibling runs the faster of the two
    precision: str = "auto"
    threads: int = field(default=1, metadata=bounds(0, 256))  # ONNX Runtime intra-op threads; 0: its default
    # engine calls when a model is loaded (startup, swap, shadow) so the first real frame pays no allocation or
    # kernel selection
    warmup_runs: int = field(default=20, metadata=bounds(0, 10000))
    swap_atol: float = field(default=1e-2, metadata=bounds(0.0, 1e6))  # nm, reference-output check on swap
    # Bright/faint pair (rtc/daemon/loop/flux_switch.py): below faint_below_flux the loop runs faint_path, a
    # model with the same input, basis, sensor and preprocessing; back above faint_below_flux * (1 +
    # faint_hysteresis). '' / 0: off (set both or neither).
    faint_path: str = ""
    # mean frame flux (raw units after the dark, over the engine's pixels; `rtc ctl status` shows it) under
    # which the faint engine runs; 0: no pair
    faint_below_flux: float = field(default=0.0, metadata=bounds(0.0, 1e15))
    # back to the bright engine only above faint_below_flux * (1 + this): a star at the threshold does not toggle
    faint_hysteresis: float = field(default=0.3, metadata=bounds(0.0, 10.0))

    def __post_init__(self) -> None:
        if bool(self.faint_path) != (self.faint_below_flux > 0):
            key = "faint_below_flux" if self.faint_path else "faint_path"
            raise conftree.ConfigError(f"engine.{key}: engine.faint_path and engine.faint_below_flux go together "
                                       f"(got faint_path={self.faint_path!r}, faint_below_flux="
                                       f"{self.faint_below_flux})")


@dataclass(frozen=True)
class PreprocessConfig:
    """Overrides of the engine metadata's preprocessing constants ('' or unset: from the metadata)."""

    reference: str = ""  # .npy of the flux-normalised reference frame, raw frame shape
    dark: str = ""  # .npy dark frame, raw frame shape
    # scale of the flux-normalised frame (engine input = (frame / flux - reference) x image_norm); unset: the metadata's
    image_norm: float | None = field(default=None, metadata=bounds(0.0, 1e12, lo_open=True))


@dataclass(frozen=True)
class ControllerConfig:
    """Modal filter start values (CACAO mfilt semantics; see rtc/controller.py)."""

    gain: float = field(default=0.3, metadata=bounds(0.0, 1.5))  # global integrator gain (times gain_factors)
    leak: float = field(default=0.0, metadata=bounds(0.0, 1.0))  # global leak per frame (times leak_factors); 0: none
    mult: float = field(default=1.0, metadata=bounds(0.0, 2.0))  # global gain multiplier (times mult_factors)
    # each mode's command is clipped to +-limit_nm x its limit_factor (a clip counts towards max_modes_at_limit)
    limit_nm: float = field(default=1000.0, metadata=bounds(0.0, 1e6))
    factors: str = ""  # optional .npz with gain_factors, leak_factors, mult_factors, limit_factors, zeropoint
    loop_on_at_start: bool = False  # close the loop as soon as it runs (false: open until `rtc ctl loop on`)


@dataclass(frozen=True)
class DmConfig:
    """DM channels: modes -> loop channel via M2C, channels summed into the combined stream."""

    m2c: str = ""  # .npy (n_act*n_act, n_modes) or .npz with 'm2c'; µm surface per nm of mode
    prefix: str = "dm00disp"  # channels `<prefix>00`.. and the combined `<prefix>`
    loop_channel: int = field(default=1, metadata=bounds(0, 11))  # the channel the loop writes (< n_channels)
    n_channels: int = field(default=3, metadata=bounds(1, 12))  # 00 flat, 01 loop, 02 offsets
    on_exit: str = field(default="flat", metadata=choices("flat", "hold"))  # loop channel at SIGTERM
    stroke_um: float = field(default=0.0, metadata=bounds(0.0, 100.0))  # saturation level, 0: no check


@dataclass(frozen=True)
class OutputsConfig:
    """Daemon output streams (names get the loop prefix)."""

    modeval: str = "modeval"  # stream `<name>_<this>`: the engine's modal estimate (n_modes, nm), every frame
    modecmd: str = "modecmd"  # stream `<name>_<this>`: the modal command (n_modes, nm), every frame
    wfsim: str = "wfsim"  # stream `<name>_<this>`: the engine input (4, P, P), every wfsim_decimation frames
    wfsim_decimation: int = field(default=0, metadata=bounds(0, 100000))  # 0: no wfsim stream
    # per-frame stage times (µs, rtc.daemon.loop.timing.STAGES order) for the recorder; '' disables
    timing: str = "timing"
    # semaphores (= concurrent readers) of every stream the daemon creates: each one is a sem_post per write
    nb_sem: int = field(default=4, metadata=bounds(1, 10))
    # circular-buffer depth of the streams the daemon creates (outputs and the loop channel; 0: none), so
    # that a reader that fell behind (the recorder: every_frame) catches up instead of losing frames;
    # 256 frames = 128 ms at 2 kHz, longer than a recorder's chunk flush or a GC pause
    cbsize: int = field(default=256, metadata=bounds(0, 100000))


@dataclass(frozen=True)
class SafetyConfig:
    """Interlocks that open the loop (and log why)."""

    # interlocks armed at start (the `safety` parameter at run time); false: limits, saturation, overrun, flux,
    # timeout and divergence never open the loop (NaN outputs and failed frames still do)
    enabled: bool = True
    flux_min: float = field(default=0.0, metadata=bounds(0.0, 1e12))  # raw ADU per frame; 0 disables
    max_modes_at_limit: int = field(default=-1, metadata=bounds(-1, 100000))  # -1: half the modes
    max_saturated: int = field(default=0, metadata=bounds(0, 1000000))  # actuators at stroke tolerated
    overrun_us: float = field(default=0.0, metadata=bounds(0.0, 1e7))  # busy time budget; 0: no check
    overrun_frames: int = field(default=100, metadata=bounds(1, 10000000))  # consecutive overruns to trip
    trip_on_timeout: bool = True  # no frame within the trigger timeout while closed
    on_trip: str = field(default="zero", metadata=choices("zero", "hold"))  # loop channel after a trip
    fallback_engine: str = ""  # linear .npz to switch to when the engine outputs NaN/Inf
    # frames failing in a row (a damaged stream, an engine error) that trip the loop, open or closed: a trip
    # with its reason (trip log, last_trip, DM per on_trip); a closed loop already opens at the first one
    frame_errors_to_trip: int = field(default=10, metadata=bounds(1, 1_000_000))
    # divergence interlock (rtc/daemon/loop/safety.py): the modal command, mode by mode over windows of
    # divergence_frames closed-loop frames, at divergence_growth x its baseline rms or more for
    # divergence_windows windows in a row (and at least divergence_min_nm rms) opens the loop. 0 frames: off.
    divergence_frames: int = field(default=50, metadata=bounds(0, 1000000))
    divergence_windows: int = field(default=3, metadata=bounds(1, 1000))  # windows in a row above the threshold
    # per-mode rms growth over the baseline that counts (the command's total rms must grow as much)
    divergence_growth: float = field(default=1.6, metadata=bounds(1.0, 1e6, lo_open=True))
    divergence_min_nm: float = field(default=100.0, metadata=bounds(0.0, 1e7))  # smallest command rms that can trip


IPC_PATH_MAX = 107
"""Longest ``ipc://`` path, bytes: a Unix socket address holds 108 bytes with its terminating NUL."""


def endpoint_problem(endpoint: str) -> str:
    """Why ``endpoint`` is not a ZeroMQ address the daemon can bind as written ('' when it is one).

    ``tcp://HOST:PORT`` (PORT 1 to 65535: no ``*`` or ``!``, which bind a random port), ``ipc://PATH`` (at most
    :data:`IPC_PATH_MAX` bytes) or ``inproc://NAME``.
    """
    if not isinstance(endpoint, str) or "://" not in endpoint:
        return "not an endpoint: expected tcp://HOST:PORT, ipc://PATH or inproc://NAME"
    scheme, _, rest = endpoint.partition("://")
    if scheme == "tcp":
        host, sep, port = rest.rpartition(":")
        if not sep or not host or not host.strip("[]"):
            return "tcp needs HOST:PORT (e.g. tcp://127.0.0.1:5560)"
        if not port.isdigit() or not 1 <= int(port) <= 65535:
            return f"port {port!r} is not a number from 1 to 65535 (a random port would not be the one logged)"
        if any(c.isspace() for c in rest):
            return "spaces in the address"
        return ""
    if scheme == "ipc":
        if not rest:
            return "ipc needs a socket path (e.g. ipc:///tmp/aol0.ctl)"
        if len(rest.encode()) > IPC_PATH_MAX:
            return f"the ipc path is {len(rest.encode())} bytes, longer than the {IPC_PATH_MAX} a Unix socket holds"
        return ""
    if scheme == "inproc":
        return "" if rest else "inproc needs a name"
    return f"scheme {scheme!r} is not one of tcp, ipc, inproc"


@dataclass(frozen=True)
class ControlConfig:
    """ZeroMQ control (REP, msgpack) and telemetry (PUB)."""

    endpoint: str = "tcp://127.0.0.1:5560"  # tcp://HOST:PORT, ipc://PATH or inproc://NAME (endpoint_problem)
    telemetry_endpoint: str = "tcp://127.0.0.1:5561"  # '' disables
    telemetry_hz: float = field(default=10.0, metadata=bounds(0.1, 1000.0))  # snapshots published per second
    # frames of per-stage timings kept for the latency percentiles (`rtc ctl stats`, status, telemetry)
    stats_ring: int = field(default=16384, metadata=bounds(16, 10000000))
    # CURVE authentication (systemd/README.md): the server's NAME.key_secret and a folder of the accepted
    # clients' NAME.key files (`rtc ctl keygen`); both or neither. Without it only loopback/ipc binds.
    curve_secret_key_file: str = ""
    curve_authorized_keys_dir: str = ""  # folder of the accepted clients' public NAME.key files

    def __post_init__(self) -> None:
        for key in ("endpoint", "telemetry_endpoint"):
            value = getattr(self, key)
            if key == "telemetry_endpoint" and value == "":
                continue
            why = endpoint_problem(value)
            if why:
                raise conftree.ConfigError(f"control.{key}: {value!r}: {why}")


@dataclass(frozen=True)
class RealtimeConfig:
    """Real-time settings, applied where permitted (logged and skipped otherwise)."""

    sched_fifo_priority: int = field(default=0, metadata=bounds(0, 99))  # 0: leave the scheduler alone
    cpus: list[int] = field(default_factory=list)  # loop thread affinity; empty: unchanged
    control_cpus: list[int] = field(default_factory=list)  # control/telemetry thread affinity
    # lock the process's memory (mlockall) so the loop never pages; needs LimitMEMLOCK or CAP_IPC_LOCK
    mlockall: bool = False
    gc_freeze: bool = True  # gc.freeze() + gc.disable() while the loop runs
    # timed waits of the loop thread (spin_us's block before polling) fire this close to their deadline; the
    # kernel's default for normal threads is 50 µs late. 0: leave it.
    timer_slack_ns: int = field(default=1, metadata=bounds(0, 10_000_000))


def _module_config(section, cls):
    """``cls`` (an operator tool's own config) built from the section's keys of the same names: its checks run
    on load, and its errors name the section's keys."""
    import dataclasses

    return cls(**{f.name: getattr(section, f.name) for f in dataclasses.fields(cls)})


@dataclass(frozen=True)
class OgTrackingSection(OgTrackingConfig):
    """Optical gains tracked in closed loop by modal dithering (rtc/daemon/loop/og_tracker.py); off by default.

    The tracker's own keys (:class:`~rtc.daemon.loop.og_tracker.OgTrackingConfig`), and what the daemon does with
    its gains:
    """

    # at each window end, gain_factors = the operator's (designed) gain_factors / g, so the loop keeps its
    # designed modal gains; `rtc ctl og off` puts the designed ones back
    apply_gains: bool = True
    # at each window end, zeropoint = g x the operator's zeropoint (the NCPA offset), so the loop reaches the
    # offset instead of overshooting it by 1/g
    apply_zeropoint: bool = True

    def tracker_config(self) -> OgTrackingConfig:
        """The tracker's config alone (without the daemon's keys)."""
        return _module_config(self, OgTrackingConfig)


@dataclass(frozen=True)
class ModalGainsSection(ModalGainConfig):
    """Pseudo-open-loop telemetry and the modal gain optimisation (rtc/daemon/loop/modal_gains.py, `rtc ctl gains
    optimise`): the optimisation's keys (:class:`~rtc.daemon.loop.modal_gains.ModalGainConfig`) and the ring."""

    # frames of pseudo-open-loop modal data the loop keeps (a ring, frames x modes float32, filled every
    # frame): what `rtc ctl gains optimise` and `rtc ctl predictor fit` work on. 0: no ring, no pseudo-open
    # loop, no predictor (both commands are refused)
    pol_ring_frames: int = field(default=0, metadata=bounds(0, 1_000_000))

    def gain_config(self) -> ModalGainConfig:
        """The optimisation's config alone (without the ring)."""
        return _module_config(self, ModalGainConfig)


@dataclass(frozen=True)
class PredictorSection(PredictorConfig):
    """Predictive control on the pseudo-open loop (rtc/daemon/loop/predictor.py, `rtc ctl predictor`); needs
    modal_gains.pol_ring_frames > 0 (the fit's data). Its keys are the predictor's own
    (:class:`~rtc.daemon.loop.predictor.PredictorConfig`)."""

    def predictor_config(self) -> PredictorConfig:
        """The predictor's config as its module types it."""
        return _module_config(self, PredictorConfig)


@dataclass(frozen=True)
class ShadowConfig:
    """A second engine on the loop's frames, after the DM post (rtc/daemon/loop/shadow.py, `rtc ctl shadow`)."""

    # model run as the shadow from the start (checked like a swap); '': none until `rtc ctl shadow load PATH`
    path: str = ""
    # `rtc ctl handover` may make the shadow the loop's engine (false: the shadow is only compared)
    may_switch: bool = True
    # the shadow must be done this long before the next frame is due (the learnt camera period); a frame
    # whose shadow run would end later is skipped and counted
    margin_us: float = field(default=50.0, metadata=bounds(0.0, 1e6))


@dataclass(frozen=True)
class HandoverConfig:
    """`rtc ctl handover`: the switch between the loop's engine and the shadow."""

    # keep the integrator and ramp the engines' mismatch (the shadow's recent mean difference) to zero over
    # ramp_frames, so the DM does not jump (`rtc ctl handover --no-bumpless`: a plain switch)
    bumpless: bool = True
    ramp_frames: int = field(default=50, metadata=bounds(1, 100000))  # frames of the bumpless ramp
    # largest actuator step the first update after the switch may make (predicted from the mismatch, the
    # gains and the M2C; with the ramp, its 1/ramp_frames share); more: the handover is refused
    max_step_um: float = field(default=0.05, metadata=bounds(0.0, 100.0, lo_open=True))


@dataclass(frozen=True)
class LoopConfig:
    """One loop's whole configuration."""

    name: str = "aol0"  # prefix of the daemon's streams (aol0_modeval, ...)
    input: InputConfig = field(default_factory=InputConfig)
    engine: EngineConfig = field(default_factory=EngineConfig)
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    dm: DmConfig = field(default_factory=DmConfig)
    outputs: OutputsConfig = field(default_factory=OutputsConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    og_tracking: OgTrackingSection = field(default_factory=OgTrackingSection)
    modal_gains: ModalGainsSection = field(default_factory=ModalGainsSection)
    predictor: PredictorSection = field(default_factory=PredictorSection)
    shadow: ShadowConfig = field(default_factory=ShadowConfig)
    handover: HandoverConfig = field(default_factory=HandoverConfig)
    base_dir: str = ""  # folder relative paths resolve against (set by load_loop_config)

    def __post_init__(self) -> None:
        if not self.name.replace("_", "").isalnum():
            raise conftree.ConfigError(f"name: must be letters, digits and '_', got {self.name!r}")
        if self.dm.loop_channel >= self.dm.n_channels:
            raise conftree.ConfigError(f"dm.loop_channel: {self.dm.loop_channel} must be < dm.n_channels "
                                       f"({self.dm.n_channels})")
        delays = {s: (getattr(self, s).delay_frames, getattr(self, s).substeps)
                  for s in ("og_tracking", "modal_gains", "predictor")}
        if len(set(delays.values())) > 1:
            odd = next(s for s, v in delays.items() if v != delays["og_tracking"])
            said = ", ".join(f"{s}.delay_frames = {d:g} / substeps = {q}" for s, (d, q) in delays.items())
            raise conftree.ConfigError(f"{odd}.delay_frames: og_tracking, modal_gains and predictor describe one loop "
                                       f"delay: give them the same delay_frames and substeps (got {said})")
        if self.predictor.enabled and self.modal_gains.pol_ring_frames == 0:
            raise conftree.ConfigError("predictor.enabled: the predictor is fitted on the pseudo-open-loop ring; "
                                       "set modal_gains.pol_ring_frames (e.g. 8192)")

    def tools_digest(self) -> str:
        """A short hash of the sections that decide what the operator's tools do to the loop's outputs
        (``[og_tracking]``, ``[modal_gains]``, ``[predictor]``): two loops with the same digest run the tools the
        same way (``status``; a HIL check compares the recording's with the daemon's)."""
        import hashlib
        import json
        from dataclasses import asdict

        text = json.dumps({s: asdict(getattr(self, s)) for s in ("og_tracking", "modal_gains", "predictor")},
                          sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def load_loop_config(path: str | Path, overrides: dict | None = None) -> LoopConfig:
    """Load and validate a loop config; relative paths will resolve against the file's folder."""
    path = Path(path)
    extra = dict(overrides or {})
    extra.setdefault("base_dir", str(path.resolve().parent))
    return conftree.load(LoopConfig, path, extra)


def resolve_path(cfg: LoopConfig, p: str) -> Path:
    """A config path: absolute as is; relative to the config's folder if it exists there, else to the CWD."""
    q = Path(p).expanduser()
    if q.is_absolute():
        return q
    if cfg.base_dir and (Path(cfg.base_dir) / q).exists():
        return Path(cfg.base_dir) / q
    return q


PATH_KEYS = (("engine", "path"), ("engine", "faint_path"), ("dm", "m2c"), ("controller", "factors"),
             ("preprocess", "reference"), ("preprocess", "dark"), ("safety", "fallback_engine"),
             ("shadow", "path"), ("control", "curve_secret_key_file"), ("control", "curve_authorized_keys_dir"))
"""The file-path keys of a loop config (section, key)."""


def write_loop_config(src: str | Path, out: str | Path, overrides: dict | None = None) -> LoopConfig:
    """Write the loop config ``src`` with ``overrides`` merged in as a self-contained TOML file ``out``.

    One source of truth for the demo and the benchmarks: they run a shipped config (``rtc/configs/*.toml``)
    with only what they must change. The result is validated first (``ConfigError`` names the dotted key),
    every key is written out, and relative file paths become absolute (resolved as ``rtc run`` resolves them
    for ``src``), so the copy runs from any folder. Returns the config as loaded back from ``out``.
    """
    cfg = load_loop_config(src, overrides)
    data = conftree.to_dict(cfg)
    data.pop("base_dir")
    for section, key in PATH_KEYS:
        if data[section].get(key):
            data[section][key] = str(resolve_path(cfg, data[section][key]).resolve())
    lines = [f"# {Path(src).name} with overrides {overrides or {}}", f"name = {toml_value(data.pop('name'))}"]
    for section, values in data.items():
        lines.append(f"\n[{section}]")
        lines += [f"{k} = {toml_value(v)}" for k, v in values.items() if v is not None]
    out = Path(out)
    out.write_text("\n".join(lines) + "\n")
    return load_loop_config(out)


