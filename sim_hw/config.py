"""The simulator's configuration tree (frozen dataclasses read from TOML by conftree).

One section per component of the simulated bench: ``telescope``, ``wfs``, ``dm``, ``modes``, ``atmosphere``,
``photons``, ``camera``, ``science``, ``timing``, ``streams``, and ``misregistration`` (how the physical bench
differs from the one the loop was calibrated on; all zero by default). :func:`load_sim_config` reads a named config
shipped in ``sim_hw/configs/`` ('small', 'magaox', 'elt_toy') or a TOML path; bad values raise
:class:`conftree.ConfigError` naming the dotted key.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import conftree
from conftree import ConfigError, bounds, choices

__all__ = [
    "SimConfig", "TelescopeConfig", "WfsConfig", "DmConfig", "ModesConfig", "AtmosphereConfig", "PhotonsConfig",
    "CameraConfig", "ScienceConfig", "TimingConfig", "StreamsConfig", "MisregistrationConfig", "load_sim_config",
    "config_names",
    "config_hash",
]

CONFIG_DIR = Path(__file__).with_name("configs")

# Las Campanas (Males & Guyon 2018; mxlib aoAtmosphere::loadLCO): heights, Cn2 fractions, speeds, directions.
_LCO_HEIGHTS = (250.0, 500.0, 1000.0, 2000.0, 4000.0, 8000.0, 16000.0)
_LCO_FRACTIONS = (0.42, 0.029, 0.062, 0.16, 0.11, 0.10, 0.12)
_LCO_SPEEDS = (10.0, 10.0, 20.0, 20.0, 25.0, 30.0, 25.0)
_LCO_DIRECTIONS = (1.05, 1.05, 1.31, 1.31, 1.75, 1.92, 1.75)


def _fail(section: str, key: str, msg: str) -> None:
    raise ConfigError(f"{section}.{key}: {msg}")


@dataclass(frozen=True)
class TelescopeConfig:
    """Aperture: kind and outer diameter (m)."""

    # magellan: Magellan Clay (0.29 central obstruction, four offset spiders); elt_toy: a downscaled ELT (six
    # spiders that cut it into six petals); circular: unobstructed
    pupil: str = field(default="magellan", metadata=choices("magellan", "elt_toy", "circular"))
    diameter_m: float = field(default=6.5, metadata=bounds(0.1, 100.0))  # outer diameter of the pupil


@dataclass(frozen=True)
class WfsConfig:
    """Pyramid WFS geometry (see docs/architecture.md: (2P, 2P) frame, pupils P - 2 margin px across)."""

    pupil_box_px: int = field(default=24, metadata=bounds(8, 512))        # P, detector px per quadrant
    # Dark detector pixels between the geometric pupil and each side of its P-px box: the unmodulated pyramid
    # diffracts light outside the geometric pupil, and the engine zeroes a 2-px border of each box.
    pupil_margin_px: int = field(default=2, metadata=bounds(0, 128))
    sampling: int = field(default=2, metadata=bounds(1, 8))               # simulation px per detector px
    padding_q: float = field(default=3.0, metadata=bounds(1.0, 16.0))     # FFT size / pupil px (focal px per l/D)
    allow_low_padding: bool = False                                       # q < 3 only when explicitly wanted
    wavelength_nm: float = field(default=875.0, metadata=bounds(100.0, 5000.0))  # sensing wavelength (OPD -> phase)
    field_stop_lambda_over_d: float = field(default=0.0, metadata=bounds(0.0, 1000.0))  # 0 -> N/2 (hcipy)
    modulated: bool = False                                               # default sensor of `rtc sim`
    # modulation radius of the modulated pyramid, λ/D at wavelength_nm (the unmodulated sensor ignores it)
    modulation_lambda_over_d: float = field(default=3.0, metadata=bounds(0.0, 50.0))
    modulation_steps: int = field(default=0, metadata=bounds(0, 512))     # 0 -> 4 ceil(2 pi r / 4)
    # fast: one forward FFT, shifted masks; exact: tilt the input per step (2x the FFTs, = hcipy's slow method)
    modulation_method: str = field(default="fast", metadata=choices("fast", "exact"))

    def __post_init__(self):
        if self.padding_q < 3.0 and not self.allow_low_padding:
            _fail("wfs", "padding_q", f"must be >= 3 (got {self.padding_q}); set wfs.allow_low_padding = true "
                  "to accept pupil-plane wrap-around errors")
        if self.pupil_box_px - 2 * self.pupil_margin_px < 4:
            _fail("wfs", "pupil_margin_px", f"{self.pupil_margin_px} leaves a pupil of "
                  f"{self.pupil_box_px - 2 * self.pupil_margin_px} px in a {self.pupil_box_px}-px box (need >= 4)")
        n = self.n_pupil
        m = int(round(self.padding_q * n))
        if m % 2:
            _fail("wfs", "padding_q", f"q * N = {self.padding_q} * {n} must be an even integer")
        if 2 * self.pupil_box_px * self.sampling > m:
            _fail("wfs", "padding_q", f"FFT size {m} is smaller than the detector crop "
                  f"{2 * self.pupil_box_px * self.sampling}; raise padding_q")

    @property
    def n_pupil(self) -> int:
        """N, simulation pixels across the pupil diameter."""
        return (self.pupil_box_px - 2 * self.pupil_margin_px) * self.sampling

    @property
    def fft_size(self) -> int:
        """M = q N, the FFT size."""
        return int(round(self.padding_q * self.n_pupil))

    @property
    def n_steps(self) -> int:
        """Modulation points on the circle (OOPAO's 4 ceil(2 pi r / 4) unless set)."""
        if self.modulation_steps:
            return self.modulation_steps
        return max(4, 4 * math.ceil(2 * math.pi * self.modulation_lambda_over_d / 4))


@dataclass(frozen=True)
class DmConfig:
    """Deformable mirror: square grid of Gaussian influence functions, surface stroke limit (um)."""

    n_act: int = field(default=14, metadata=bounds(2, 200))  # actuators across the square grid (n_act x n_act)
    # influence of an actuator at its neighbours' centres (sets the Gaussian width; 0.15: Boston Micromachines MEMS)
    crosstalk: float = field(default=0.15, metadata=bounds(0.01, 0.9))
    pitch_m: float = field(default=0.0, metadata=bounds(0.0, 10.0))        # 0 -> D / n_act
    stroke_um: float = field(default=1.75, metadata=bounds(0.01, 100.0))   # |surface| limit per actuator
    # Petal-segmented mirror (the ELT's M4; telescope.pupil = "elt_toy"): an actuator pushes its own petal only,
    # so petal pistons are DM degrees of freedom and no influence function bridges a spider.
    segmented: bool = False


@dataclass(frozen=True)
class MisregistrationConfig:
    """Physical bench vs the calibrated one: the modal basis, M2C and reconstructors stay nominal.

    The DM actuator grid is rotated about the pupil centre by ``dm_rotation_deg`` (counter-clockwise from +x to +y,
    x the column and y the row index), then shifted by ``dm_shift_act`` = (x, y) actuator pitches; only the surface
    the simulator applies uses the moved influence functions. ``wfs_pupil_shift_px`` = (x, y) shifts the four pupil
    images on the WFS detector by that many detector pixels (a phase ramp after the pyramid: the PSF on the
    pyramid apex does not move).
    """

    # (x, y) shift of the DM actuator grid, actuator pitches (after the rotation)
    dm_shift_act: tuple[float, float] = field(default=(0.0, 0.0), metadata=bounds(-2.0, 2.0))
    # rotation of the DM actuator grid about the pupil centre, counter-clockwise from +x (column) to +y (row)
    dm_rotation_deg: float = field(default=0.0, metadata=bounds(-45.0, 45.0))
    # (x, y) shift of the four pupil images on the WFS detector, detector px (the PSF on the apex stays put)
    wfs_pupil_shift_px: tuple[float, float] = field(default=(0.0, 0.0), metadata=bounds(-2.0, 2.0))


@dataclass(frozen=True)
class ModesConfig:
    """Modal basis: Fourier modes on the DM, orthonormalised on the pupil, lowest spatial frequency first."""

    # fourier: Fourier modes, lowest spatial frequency first; petals+fourier: the five petal pistons first
    # (needs telescope.pupil = "elt_toy")
    kind: str = field(default="fourier", metadata=choices("fourier", "petals+fourier"))
    n_modes: int = field(default=140, metadata=bounds(1, 20000))   # the default 14x14 DM supports 146
    max_radius_cpp: float = field(default=0.0, metadata=bounds(0.0, 500.0))  # 0 -> n_act / 2 (DM Nyquist)
    reject_tol: float = field(default=0.1, metadata=bounds(1e-6, 0.99))       # drop modes with less new content
    # Tikhonov weight of the DM fit, relative to the most-seen actuator: keeps barely-seen edge actuators small.
    regularisation: float = field(default=1e-2, metadata=bounds(0.0, 10.0))
    # keep a basis that took over 2 s to build under $UPWFS_CACHE_DIR (default ~/.cache/upwfs-rtc) and reuse it
    cache: bool = True


@dataclass(frozen=True)
class AtmosphereConfig:
    """Multi-layer von Karman frozen flow (defaults: Las Campanas, 7 layers)."""

    r0_m: float = field(default=0.16, metadata=bounds(0.01, 10.0, lo_open=True))  # Fried parameter at r0_wavelength_nm
    r0_wavelength_nm: float = field(default=500.0, metadata=bounds(100.0, 5000.0))  # wavelength r0_m is given at
    outer_scale_m: float = field(default=25.0, metadata=bounds(0.1, 1e4))  # von Karman outer scale L0
    # layer altitudes: their number is the number of layers (on-axis, so the heights do not change the OPD)
    heights_m: tuple[float, ...] = field(default=_LCO_HEIGHTS, metadata=bounds(0.0, 1e5))
    # each layer's share of the turbulence (Cn2 weights, normalised to sum 1; one per layer)
    cn2_fractions: tuple[float, ...] = field(default=_LCO_FRACTIONS, metadata=bounds(0.0, 1.0))
    wind_speeds_m_s: tuple[float, ...] = field(default=_LCO_SPEEDS, metadata=bounds(0.0, 200.0))  # each layer's, m/s
    # rad per layer, from +x (column) towards +y (row): the direction the pupil moves over the layer's screen
    wind_directions_rad: tuple[float, ...] = _LCO_DIRECTIONS
    wind_scale: float = field(default=1.0, metadata=bounds(0.0, 100.0))  # multiplies every wind speed (0: frozen)
    screen_px: int = field(default=0, metadata=bounds(0, 16384))   # 0 -> power of 2 >= max(4 L0, 8 D)
    enabled: bool = True  # false: no turbulence and no petal pistons (only the DM shapes the wavefront)
    # Low-wind effect / petal piston of a segmented pupil (telescope.pupil = "elt_toy"): each petal's piston is
    # a sum of 8 random cosines with frequencies up to lwe_bandwidth_hz, this rms per petal (differential: the
    # mean over the petals is removed). 0: none.
    lwe_petal_rms_nm: float = field(default=0.0, metadata=bounds(0.0, 1e5))
    # highest frequency of the petal-piston cosines (each drawn uniform in 0.05-1 x this)
    lwe_bandwidth_hz: float = field(default=2.0, metadata=bounds(0.0, 1000.0, lo_open=True))

    def __post_init__(self):
        n = len(self.heights_m)
        for key in ("cn2_fractions", "wind_speeds_m_s", "wind_directions_rad"):
            if len(getattr(self, key)) != n:
                _fail("atmosphere", key, f"needs one value per layer ({n} heights_m), got {len(getattr(self, key))}")
        if n == 0:
            _fail("atmosphere", "heights_m", "needs at least one layer")
        if sum(self.cn2_fractions) <= 0:
            _fail("atmosphere", "cn2_fractions", "must not all be zero")
        if self.screen_px and self.screen_px & (self.screen_px - 1):
            _fail("atmosphere", "screen_px", f"must be a power of two (or 0 for automatic), got {self.screen_px}")


@dataclass(frozen=True)
class PhotonsConfig:
    """Photon budget: guide-star magnitude and the WFS zero point (detected ph/s at magnitude 0)."""

    magnitude: float = field(default=8.0, metadata=bounds(-5.0, 30.0))  # mag, of the guide star (in the WFS band)
    # photons/s detected by the WFS at magnitude 0 (QE included)
    zero_point_ph_s: float = field(default=5.3e10, metadata=bounds(1.0, 1e15))
    throughput: float = field(default=1.0, metadata=bounds(0.0, 1.0, lo_open=True))  # multiplies zero_point_ph_s


@dataclass(frozen=True)
class CameraConfig:
    """WFS camera (OCAM2K-like EMCCD): noise model and its parameters."""

    # emccd: Poisson, EM register (Gamma), read noise, / gain; poisson: Poisson only (dark and CIC included);
    # noiseless: the expected photons
    model: str = field(default="emccd", metadata=choices("emccd", "poisson", "noiseless"))
    em_gain: float = field(default=600.0, metadata=bounds(1.0, 1e4))  # EM register gain (the frame is divided by it)
    read_noise_e: float = field(default=180.0, metadata=bounds(0.0, 1e4))      # output amplifier, before /gain
    dark_e_px_s: float = field(default=20.0, metadata=bounds(0.0, 1e6))  # dark current, e-/px/s
    cic_e_px_frame: float = field(default=0.001, metadata=bounds(0.0, 1.0))  # clock-induced charge, e-/px per frame


@dataclass(frozen=True)
class ScienceConfig:
    """Science camera: PSF wavelength, sampling (px per lambda/D), image size, decimation of the stream."""

    # wavelength of the science camera's monochromatic PSF (and of its Strehl ratios)
    wavelength_nm: float = field(default=1600.0, metadata=bounds(100.0, 20000.0))
    oversampling: int = field(default=2, metadata=bounds(1, 8))  # image px per λ/D (2: Nyquist)
    image_px: int = field(default=64, metadata=bounds(8, 1024))  # side of the science image (a cut-out of the PSF)
    # the science stream is written every this many WFS frames (the long exposure takes every frame)
    decimation: int = field(default=10, metadata=bounds(1, 100000))
    # non-common-path aberration: a static power-law map on the science path only (the WFS never sees it), nm rms
    # over the pupil, piston and tip-tilt removed; 0: none. The loop cancels it through its zeropoint
    # (`SimBench.ncpa_opd_nm` projected on the modes, sign flipped)
    ncpa_nm: float = field(default=0.0, metadata=bounds(0.0, 2000.0))
    ncpa_index: float = field(default=3.0, metadata=bounds(0.0, 6.0))  # power-law index of its PSD
    ncpa_seed: int = field(default=0, metadata=bounds(0))  # seed of its map (independent of the run's seed)


@dataclass(frozen=True)
class TimingConfig:
    """Loop timing: frame rate, command latency from mid-exposure (frames), sub-steps per frame."""

    # WFS frames per second of simulated time (and the realtime clock's cadence)
    frame_rate_hz: float = field(default=2000.0, metadata=bounds(1.0, 1e5))
    # lockstep clock: from mid-exposure of frame k to its command's application, at (k + 1/2 + this) T; this + 1/2
    # must be a multiple of 1/substeps (the realtime clock has the real latency instead)
    loop_delay_frames: float = field(default=1.5, metadata=bounds(0.0, 100.0))
    # time steps per exposure: where a DM command may start (and, with integrate = "intensity", the atmosphere's)
    substeps: int = field(default=2, metadata=bounds(1, 64))
    # opd: one WFS frame of the exposure's mean OPD (atmosphere at mid-exposure); intensity: one per sub-step,
    # intensities averaged (substeps x the cost)
    integrate: str = field(default="opd", metadata=choices("opd", "intensity"))
    # lockstep clock: longest wait for the DM's update after a frame, then the last command and a timeout counted
    dm_timeout_s: float = field(default=1.0, metadata=bounds(0.0, 3600.0, lo_open=True))
    status_interval_s: float = field(default=5.0, metadata=bounds(0.1, 3600.0))  # period of the status log line

    def __post_init__(self):
        # The command is applied at (k + 1/2 + delay) T, which must fall on a sub-step boundary.
        x = (0.5 + self.loop_delay_frames) * self.substeps
        if abs(x - round(x)) > 1e-9:
            _fail("timing", "loop_delay_frames", f"{self.loop_delay_frames} + 0.5 must be a multiple of "
                  f"1/substeps = 1/{self.substeps}; change timing.substeps or the delay")


@dataclass(frozen=True)
class StreamsConfig:
    """Stream names used by `rtc sim`."""

    camera: str = "camwfs"  # the raw WFS frames (2P, 2P) the simulator writes
    dm: str = "dm00disp"  # the combined DM command it reads (n_act, n_act), µm of surface
    science: str = "camsci"  # the science PSF (image_px, image_px), every science.decimation frames
    truth: str = "simtruth"  # the true modal residual (n_modes, nm) of every frame
    # circular buffer of the camera stream: a recorder that falls behind catches up from it (256 frames = 128 ms at
    # 2 kHz, as the daemon's outputs; a 16-frame buffer lost 125 of 20,000 frames on a loaded 2-core machine)
    camera_cbsize: int = field(default=256, metadata=bounds(0, 4096))

    def __post_init__(self):
        # the streams package's own name rule (letters, digits, _ . + -; no path separators)
        from streams import StreamValueError, stream_path

        names = {}
        for key in ("camera", "dm", "science", "truth"):
            name = getattr(self, key)
            try:
                stream_path(name)
            except StreamValueError as exc:
                _fail("streams", key, str(exc))
            if name in names:
                _fail("streams", key, f"{name!r} is also streams.{names[name]}; every stream needs its own name")
            names[name] = key


@dataclass(frozen=True)
class SimConfig:
    """The whole simulated bench."""

    # the bench's name: part of the modal basis id (`<name>-<kind>-<n_modes>-v1`) that models and M2Cs carry
    name: str = "custom"
    seed: int = field(default=0, metadata=bounds(0, 2**63 - 1))  # phase screens and camera noise (`--seed` overrides)
    telescope: TelescopeConfig = field(default_factory=TelescopeConfig)
    wfs: WfsConfig = field(default_factory=WfsConfig)
    dm: DmConfig = field(default_factory=DmConfig)
    modes: ModesConfig = field(default_factory=ModesConfig)
    atmosphere: AtmosphereConfig = field(default_factory=AtmosphereConfig)
    photons: PhotonsConfig = field(default_factory=PhotonsConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    science: ScienceConfig = field(default_factory=ScienceConfig)
    timing: TimingConfig = field(default_factory=TimingConfig)
    streams: StreamsConfig = field(default_factory=StreamsConfig)
    misregistration: MisregistrationConfig = field(default_factory=MisregistrationConfig)

    def __post_init__(self):
        if self.modes.kind == "petals+fourier" and self.telescope.pupil != "elt_toy":
            _fail("modes", "kind", "'petals+fourier' needs telescope.pupil = 'elt_toy'")
        if self.atmosphere.lwe_petal_rms_nm and self.telescope.pupil != "elt_toy":
            _fail("atmosphere", "lwe_petal_rms_nm", "petal pistons need telescope.pupil = 'elt_toy'")
        if self.dm.segmented and self.telescope.pupil != "elt_toy":
            _fail("dm", "segmented", "a petal-segmented DM needs telescope.pupil = 'elt_toy'")
        if self.dm.segmented and self.misregistration.dm_rotation_deg:
            _fail("misregistration", "dm_rotation_deg", "not supported with dm.segmented")


def config_names() -> list[str]:
    """Names of the configs shipped in sim_hw/configs/."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))


def load_sim_config(name_or_path: str | Path = "small", overrides: dict | None = None) -> SimConfig:
    """Load a shipped config by name ('small', 'magaox', 'elt_toy') or a TOML file by path.

    Parameters
    ----------
    name_or_path : str or Path
        Config name or path to a ``.toml`` file.
    overrides : dict, optional
        Nested dict of values that win over the file, e.g. ``{"photons": {"magnitude": 10.0}}``.

    Raises
    ------
    conftree.ConfigError
        Unknown name, unknown key or bad value (the message names the dotted key).
    """
    text = str(name_or_path)
    path = Path(text)
    if not text.endswith(".toml") and not path.exists():
        path = CONFIG_DIR / f"{text}.toml"
        if not path.exists():
            raise ConfigError(f"{text}: no such simulator config (shipped: {', '.join(config_names())}; "
                              "or give a path to a .toml file)")
    return conftree.load(SimConfig, path, overrides)


def config_hash(cfg, *sections: str) -> str:
    """Short stable hash of the named sections of ``cfg`` (all when none), for on-disk caches."""
    data = conftree.to_dict(cfg)
    if sections:
        data = {s: data[s] for s in sections}
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]
