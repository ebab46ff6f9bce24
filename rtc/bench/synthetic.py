"""A synthetic loop kit: a linear reconstructor file, an M2C matrix and camera frames of the right shapes.

Where it sits: beside the daemon, for its tests and for ``rtc bench loop`` (which must run without a trained
model or the simulator). Nothing here models optics: the frames are a smooth four-pupil pattern plus noise, the
control matrix is random and small, so the loop's arithmetic, streams and timing are exercised at the real
sizes (P = 24 small: 48x48 frames, (4, 24, 24) engine input).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from conftree import toml_value
from engines import ModelMetadata, PreprocessParams, normalise_reference, save_linear

__all__ = ["SyntheticKit", "make_kit", "pupil_frame", "reference_frames", "write_config"]


@dataclass(frozen=True)
class SyntheticKit:
    """Files and shapes of a synthetic loop.

    Attributes
    ----------
    engine_path, m2c_path : Path
        Linear reconstructor ``.npz`` and M2C ``.npy`` (µm per nm).
    frame_shape : (2P, 2P)
        Raw camera frame shape.
    reference_raw : ndarray
        The flat-wavefront raw frame (photons); frames near it give small modes.
    n_modes, n_act : int
    """

    engine_path: Path
    m2c_path: Path
    frame_shape: tuple[int, int]
    reference_raw: np.ndarray
    n_modes: int
    n_act: int


def pupil_frame(p: int, flux: float = 1e4) -> np.ndarray:
    """A (2P, 2P) float32 frame with four smooth discs of ``P - 4`` pixels (photons, total ``flux``)."""
    y, x = np.mgrid[:p, :p] - (p - 1) / 2.0
    disc = (np.hypot(y, x) <= (p - 4) / 2.0).astype(np.float64) * (1.0 + 0.1 * np.cos(x / 3.0))
    frame = np.block([[disc, disc * 1.05], [disc * 0.95, disc]])
    return (frame * flux / frame.sum()).astype(np.float32)


def reference_frames(reference: np.ndarray, n: int = 32, flux: float = 2e4, seed: int = 0) -> list[np.ndarray]:
    """``n`` camera frames of a flat wavefront: a model's normalised reference at ``flux`` photons, photon noise.

    What a loop sees on a calibration source: the modes it reconstructs stay at noise level, so a benchmark
    can run the loop closed with every safety check on without the integrator running away.
    """
    rng = np.random.default_rng(seed)
    mean = np.clip(np.asarray(reference, np.float64), 0.0, None) * flux
    return [rng.poisson(mean).astype(np.float32) for _ in range(n)]


def make_kit(directory: str | Path, p: int = 24, n_modes: int = 100, n_act: int = 24, seed: int = 0,
             basis_id: str = "synthetic-v1") -> SyntheticKit:
    """Write a linear engine and an M2C into ``directory``; returns their paths and shapes.

    Parameters
    ----------
    directory : str or Path
        Folder for ``linear.npz`` and ``m2c.npy``.
    p : int
        Pupil box P (the engine input is (4, P, P), frames (2P, 2P)).
    n_modes, n_act : int
        Controlled modes and DM actuators across.
    seed : int
        RNG seed of the control matrix and M2C.
    """
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    ref_raw = pupil_frame(p)
    prm = PreprocessParams(frame_shape=(2 * p, 2 * p), pupil_box=p, reference=normalise_reference(ref_raw),
                           image_norm=float(4 * p * p))
    meta = ModelMetadata(input_shape=(4, p, p), n_modes=n_modes, basis_id=basis_id,
                         training_data_hash="synthetic", code_version="rtc.bench.synthetic", kind="linear",
                         preprocess=prm)
    cm = rng.standard_normal((n_modes, 4 * p * p)).astype(np.float32) * 10.0
    engine_path = save_linear(d / "linear.npz", cm, meta)
    m2c = (rng.standard_normal((n_act * n_act, n_modes)) * 1e-3).astype(np.float32)
    m2c_path = d / "m2c.npy"
    np.save(m2c_path, m2c)
    return SyntheticKit(engine_path, m2c_path, (2 * p, 2 * p), ref_raw, n_modes, n_act)


def write_config(path: str | Path, kit: SyntheticKit, engine: str | Path | dict | None = None,
                 **sections: dict) -> Path:
    """Write a loop TOML for ``kit`` (engine and M2C paths filled in); ``sections`` add/override tables.

    ``engine`` is the engine file, or a dict of ``[engine]`` keys added to the kit's engine path."""
    if isinstance(engine, dict):
        sections = {**sections, "engine": engine}
        engine = None
    tables: dict[str, dict] = {"engine": {"path": str(engine or kit.engine_path)}, "dm": {"m2c": str(kit.m2c_path)}}
    top: dict = {}
    for name, values in sections.items():
        if isinstance(values, dict):
            tables.setdefault(name, {}).update(values)
        else:
            top[name] = values
    lines = [f"{k} = {toml_value(v)}" for k, v in top.items()]
    for name, values in tables.items():
        lines.append(f"\n[{name}]")
        lines += [f"{k} = {toml_value(v)}" for k, v in values.items()]
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path




def paced(n_frames: int, rate_hz: float, spin_us: float):
    """Yield (k, late) at an absolute cadence of ``rate_hz`` from 20 ms from now: sleep most of the way to each
    post time, spin the last ``spin_us``; ``late`` is whether frame k is more than one period behind (a camera
    post the loop could not have prevented)."""
    import time

    period = int(round(1e9 / rate_hz))
    spin_ns = int(spin_us * 1e3)
    t0 = time.monotonic_ns() + 20_000_000
    for k in range(n_frames):
        target = t0 + k * period
        while True:
            dt = target - time.monotonic_ns()
            if dt <= 0:
                break
            if dt > spin_ns + 50_000:
                time.sleep((dt - spin_ns) / 1e9)
        yield k, -dt > period
