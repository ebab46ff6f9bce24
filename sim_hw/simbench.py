"""The simulated bench as one object: every physics component of a config, with no streams.

``build_bench(cfg, seed)`` wires pupil -> atmosphere -> DM -> pyramid WFS -> EMCCD camera, plus the modal basis
and the science camera. ``cfg.misregistration`` moves the physical DM grid and the WFS pupil images; the
modal basis is always built on the nominal DM (it is what the loop was calibrated with). The stream processes
(:mod:`sim_hw.process`), the calibration and training-data code use this object; nothing here imports ``streams``.
"""

from __future__ import annotations

import numpy as np

from .atmosphere import Atmosphere
from .camera import EmccdCamera, photons_per_frame
from .dm import DeformableMirror
from .modes import ModalBasis, build_modal_basis
from .pupils import make_pupil, petal_masks, petal_of
from .pyramid import PyramidSensor
from .science import ScienceCamera, ncpa_map

__all__ = ["SimBench", "build_bench"]


class SimBench:
    """All physics objects of one simulated bench.

    Attributes
    ----------
    cfg : SimConfig
    pupil : ndarray
        (N, N) float32 transmission.
    mask : ndarray
        (N, N) bool, pupil >= 0.5 (where modes are orthonormal and rms are measured).
    dm : DeformableMirror
    atmosphere : Atmosphere or None
        None when ``atmosphere.enabled`` is false.
    camera : EmccdCamera
    science : ScienceCamera
    """

    def __init__(self, cfg, seed: int = 0):
        self.cfg = cfg
        self.seed = seed
        n, d = cfg.wfs.n_pupil, cfg.telescope.diameter_m
        self.pupil = make_pupil(cfg.telescope.pupil, n, d)
        self.mask = self.pupil >= 0.5
        mis = cfg.misregistration
        seg = {"segments": petal_masks(n, d), "segment_of": petal_of} if cfg.dm.segmented else {}
        self.dm = DeformableMirror(cfg.dm, n, d, shift_act=mis.dm_shift_act, rotation_deg=mis.dm_rotation_deg,
                                   **seg)
        # Independent streams for the screens and the camera noise, both from the one seed.
        ss = np.random.SeedSequence(seed)
        screen_seq, self._noise_seq = ss.spawn(2)
        self.atmosphere = (Atmosphere(cfg.atmosphere, n, d, np.random.default_rng(screen_seq))
                           if cfg.atmosphere.enabled else None)
        self.camera = EmccdCamera(cfg.camera, cfg.timing.frame_rate_hz)
        self.science = ScienceCamera(self.pupil, cfg.science)
        sc = cfg.science
        self.ncpa_opd_nm: np.ndarray | None = (ncpa_map(self.mask, sc.ncpa_nm, sc.ncpa_index, sc.ncpa_seed)
                                               if sc.ncpa_nm > 0 else None)
        """The static science-path aberration (``science.ncpa_nm``), (N, N) nm; None without one."""
        self._wfs: dict[bool, PyramidSensor] = {}
        self._modes: ModalBasis | None = None

    @property
    def n(self) -> int:
        """Simulation pixels across the pupil."""
        return self.pupil.shape[0]

    @property
    def modes(self) -> ModalBasis:
        """The modal basis (built on first use; the MagAO-X one comes from the disk cache after the first build)."""
        if self._modes is None:
            modes = build_modal_basis(self.cfg, self.dm, self.pupil)
            modes.basis_id = f"{self.cfg.name}-{modes.kind}-{modes.n_modes}-v1"
            self._modes = modes
        return self._modes

    def noise_rng(self) -> np.random.Generator:
        """A fresh generator for camera noise, the same for every call (deterministic runs)."""
        return np.random.default_rng(self._noise_seq)

    def photons_per_frame(self, magnitude: float | None = None) -> float:
        """Detected photons per WFS frame at ``magnitude`` (the config's when None)."""
        p = self.cfg.photons
        m = p.magnitude if magnitude is None else magnitude
        return photons_per_frame(m, p.zero_point_ph_s, p.throughput, self.cfg.timing.frame_rate_hz)

    def wfs(self, modulated: bool) -> PyramidSensor:
        """The pyramid sensor (built once per kind), with the config's photons per frame."""
        key = bool(modulated)
        if key not in self._wfs:
            self._wfs[key] = PyramidSensor(self.pupil, self.cfg.wfs, modulated=key, photons=self.photons_per_frame(),
                                           pupil_shift_px=self.cfg.misregistration.wfs_pupil_shift_px)
        return self._wfs[key]

    def reference_frame(self, modulated: bool) -> np.ndarray:
        """Noiseless flat-wavefront frame (2P, 2P) float32, photons at the config's magnitude."""
        return self.wfs(modulated).reference_frame()

    def valid_pixel_mask(self) -> np.ndarray:
        """(2P, 2P) bool detector pixels inside the four geometric pupil images."""
        return self.wfs(False).valid_pixel_mask()


def build_bench(cfg, seed: int | None = None) -> SimBench:
    """Build every physics object of ``cfg`` (seed: ``cfg.seed`` when None). Streams are not touched."""
    return SimBench(cfg, cfg.seed if seed is None else seed)
