"""Training chunks from recorded bench pairs (DM shapes or modal coefficients + raw WFS frames).

Where it sits: the bench-side twin of :func:`rtc.offline.datagen.generate_dataset` (the seed calibrates on the internal
source): frames from an ``npz`` (or a record session exported to one) are preprocessed by the daemon's own
``engines.Preprocessor`` (``run_batch``, the same kernel) and written in the trainer's chunk format with the same
manifest, so ``rtc train``'s trainer and export treat them exactly like simulated data.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from rtc.offline.datagen import _array_sha, _check_description, _finalize
from rtc.offline.errors import DatagenError
from rtc.offline.progress import Progress

__all__ = ["chunks_from_pairs", "load_pairs_npz"]


def load_pairs_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Read recorded bench pairs: ``frames`` (n, 2P, 2P) and ``coefficients`` (n, n_modes, nm) or
    ``dm_commands`` (n, n_act, n_act, µm surface).

    Raises
    ------
    DatagenError
        If the file lacks ``frames`` or both target arrays.
    """
    try:
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise DatagenError(f"{path}: cannot read pairs ({exc})") from None
    if "frames" not in data or not ({"coefficients", "dm_commands"} & set(data)):
        raise DatagenError(f"{path}: needs 'frames' and 'coefficients' or 'dm_commands' arrays, has {sorted(data)}")
    return data


def chunks_from_pairs(
    out_dir: str | Path,
    frames: np.ndarray,
    preprocess_params: Any,
    *,
    coefficients: np.ndarray | None = None,
    dm_commands_um: np.ndarray | None = None,
    c2m: np.ndarray | None = None,
    chunk_size: int = 2000,
    basis_id: str = "unknown",
    source: str = "bench",
    progress: bool = True,
) -> dict[str, Any]:
    """Turn recorded (DM shape, raw frame) pairs into training chunks, preprocessed like simulated ones.

    Parameters
    ----------
    out_dir : path
    frames : ndarray, shape (n, 2P, 2P)
        Raw camera frames.
    preprocess_params : engines.PreprocessParams
        The constants the daemon will use (reference taken on the same bench, flat DM).
    coefficients : ndarray, shape (n, n_modes), optional
        Applied modal coefficients (nm) -- the targets.
    dm_commands_um : ndarray, shape (n, n_act, n_act), optional
        Applied DM shapes (µm surface) relative to the flat, converted with ``c2m``.
    c2m : ndarray, shape (n_modes, n_act*n_act), optional
        Command-to-mode matrix (nm per µm), e.g. ``bench.modes.c2m``.
    chunk_size, basis_id, source, progress
        Chunking, the basis identifier recorded in the manifest, a free-text origin, progress bar.

    Returns
    -------
    dict, the manifest.

    Raises
    ------
    DatagenError
        On missing targets or mismatched lengths.
    """
    from engines import Preprocessor

    frames = np.asarray(frames)
    if coefficients is None:
        if dm_commands_um is None or c2m is None:
            raise DatagenError("chunks_from_pairs: pass coefficients, or dm_commands_um together with c2m")
        cmds = np.asarray(dm_commands_um, dtype=np.float64).reshape(len(dm_commands_um), -1)
        coefficients = cmds @ np.asarray(c2m, dtype=np.float64).T
    y_all = np.asarray(coefficients, dtype=np.float32)
    if len(y_all) != len(frames):
        raise DatagenError(f"chunks_from_pairs: {len(frames)} frames but {len(y_all)} targets")
    from engines.training.data import write_chunk

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pre = Preprocessor(preprocess_params)
    p = frames.shape[-1] // 2
    n_chunks = math.ceil(len(frames) / chunk_size)
    description = {"kind": "pairs", "source": source, "n": int(len(frames)), "chunk_size": int(chunk_size),
                   "frames_sha256": _array_sha(frames), "targets_sha256": _array_sha(y_all)}
    _check_description(out, description, overwrite=True)  # pairs are cheap to redo: always regenerate
    bar = Progress(len(frames), f"pairs {out.name}", "samples", enabled=progress)
    for i in range(n_chunks):
        sl = slice(i * chunk_size, min((i + 1) * chunk_size, len(frames)))
        x = pre.run_batch(np.asarray(frames[sl], dtype=np.float32))
        y = y_all[sl]
        write_chunk(out, i, x, y, rms_nm=np.linalg.norm(y, axis=1).astype(np.float32))
        bar.update(len(x))
    bar.close()
    header = {"generator": description, "n_modes": int(y_all.shape[1]), "input_shape": [4, p, p],
              "basis_id": basis_id, "preprocess": preprocess_params.to_dict()}
    return _finalize(out, header, n_chunks)
