"""Training-data chunks on disk: the contract between the data generator and the trainer.

Where it sits: ``rtc train`` data generation (simulator or recorded bench pairs) -> preprocess with
:meth:`engines.Preprocessor.run_batch` -> :func:`write_chunk` (one call per chunk, from any worker process) ->
:func:`finalize_dataset` -> :class:`ChunkDataset` -> trainer.

Layout of a dataset directory::

    x_00000.npy       (N, 4, P, P) float32, preprocessed frames (exactly the daemon's preprocessing)
    y_00000.npy       (N, n_modes) float32, true modal coefficients, nm rms of the orthonormal basis
    aux_00000.npz     optional per-sample extras, each (N,): e.g. rms_nm, magnitude, psd_index
    chunk_00000.json  {"index", "n", "sha256", "aux"}: written last, atomically; its presence = chunk complete
    manifest.json     header (input_shape, n_modes, basis_id, preprocess, generator info) + chunk list + hash

Chunks are independent files so parallel workers need no coordination and a killed run resumes by skipping the
indices in :func:`completed_chunks`. The dataset ``hash`` (sha256 over the header and the chunk hashes, in index
order) goes into the model metadata as ``training_data_hash``.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

__all__ = ["ChunkDataset", "completed_chunks", "finalize_dataset", "load_manifest", "write_chunk"]

FORMAT = "upwfs-train-chunks"


def _atomic_save_npy(path: Path, a: np.ndarray) -> None:
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    with tmp.open("wb") as f:
        np.save(f, a)
    os.replace(tmp, path)


def write_chunk(root: str | Path, index: int, x: np.ndarray, y: np.ndarray, **aux: np.ndarray) -> dict:
    """Write chunk ``index`` (safe from parallel processes, one writer per index).

    Parameters
    ----------
    root : str or Path
        Dataset directory (created if needed).
    index : int
        Chunk number, 0..99999.
    x : (N, 4, P, P) float32
        Preprocessed frames.
    y : (N, n_modes) float32
        True coefficients, nm.
    **aux : (N,) arrays
        Optional per-sample values (``rms_nm``, ``magnitude``, ...), kept for evaluation plots.

    Returns
    -------
    dict
        The chunk record (also written as ``chunk_XXXXX.json``).
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    x = np.ascontiguousarray(x, np.float32)
    y = np.ascontiguousarray(y, np.float32)
    if x.ndim != 4 or x.shape[1] != 4 or y.ndim != 2 or len(x) != len(y):
        raise ValueError(f"chunk {index}: need x (N,4,P,P) and y (N,n_modes) with the same N, got {x.shape}, {y.shape}")
    for k, v in aux.items():
        if np.shape(v) != (len(x),):
            raise ValueError(f"chunk {index}: aux {k!r} must have shape ({len(x)},), got {np.shape(v)}")
    tag = f"{index:05d}"
    _atomic_save_npy(root / f"x_{tag}.npy", x)
    _atomic_save_npy(root / f"y_{tag}.npy", y)
    if aux:
        tmp = root / f"aux_{tag}.npz.tmp{os.getpid()}"
        with tmp.open("wb") as f:
            np.savez(f, **{k: np.asarray(v) for k, v in aux.items()})
        os.replace(tmp, root / f"aux_{tag}.npz")
    h = hashlib.sha256()
    h.update(x.tobytes())
    h.update(y.tobytes())
    record = {"index": int(index), "n": int(len(x)), "sha256": h.hexdigest(), "aux": sorted(aux)}
    tmp = root / f"chunk_{tag}.json.tmp{os.getpid()}"
    tmp.write_text(json.dumps(record))
    os.replace(tmp, root / f"chunk_{tag}.json")
    return record


def completed_chunks(root: str | Path) -> set[int]:
    """Indices whose chunk is complete (its ``chunk_XXXXX.json`` exists): skip them when resuming."""
    return {int(p.stem.split("_")[1]) for p in Path(root).glob("chunk_*.json")}


def finalize_dataset(root: str | Path, header: dict) -> dict:
    """Gather the chunk records into ``manifest.json`` with the dataset hash.

    Parameters
    ----------
    root : str or Path
    header : dict
        At least ``input_shape`` ([4, P, P]) and ``n_modes``; also ``basis_id``, ``preprocess``
        (:meth:`PreprocessParams.to_dict`) and generator settings (seed, magnitudes, rms range...).

    Returns
    -------
    dict
        The manifest.
    """
    root = Path(root)
    records = sorted((json.loads(p.read_text()) for p in root.glob("chunk_*.json")), key=lambda r: r["index"])
    if not records:
        raise FileNotFoundError(f"{root}: no complete chunks to finalize")
    h = hashlib.sha256(json.dumps(header, sort_keys=True).encode())
    for r in records:
        h.update(r["sha256"].encode())
    manifest = {"format": FORMAT, "version": 1, **header, "chunks": records,
                "n_samples": sum(r["n"] for r in records), "hash": "sha256:" + h.hexdigest()}
    tmp = root / "manifest.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=1))
    os.replace(tmp, root / "manifest.json")
    return manifest


def load_manifest(root: str | Path) -> dict:
    """Read ``manifest.json``; FileNotFoundError / ValueError with the fix in the message."""
    path = Path(root) / "manifest.json"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no manifest; run finalize_dataset (rtc train generates it)")
    m = json.loads(path.read_text())
    if m.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} manifest (format={m.get('format')!r})")
    return m


class ChunkDataset:
    """Memory-mapped view of a finalized dataset directory.

    Parameters
    ----------
    root : str or Path

    Attributes
    ----------
    manifest : dict
    input_shape : (4, P, P)
    n_modes : int
    hash : str
    chunks : list of (x, y) memory-mapped arrays, in index order
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.manifest = load_manifest(self.root)
        self.input_shape = tuple(self.manifest["input_shape"])
        self.n_modes = int(self.manifest["n_modes"])
        self.hash = self.manifest["hash"]
        self.chunks = []
        for r in self.manifest["chunks"]:
            tag = f"{r['index']:05d}"
            x = np.load(self.root / f"x_{tag}.npy", mmap_mode="r")
            y = np.load(self.root / f"y_{tag}.npy", mmap_mode="r")
            if x.shape[1:] != self.input_shape or y.shape != (len(x), self.n_modes) or len(x) != r["n"]:
                raise ValueError(f"{self.root}: chunk {tag} shapes {x.shape}, {y.shape} disagree with the manifest")
            self.chunks.append((x, y))

    def __len__(self) -> int:
        return sum(len(x) for x, _ in self.chunks)

    def aux(self, name: str) -> np.ndarray:
        """Concatenate one aux field over all chunks (KeyError if a chunk lacks it)."""
        parts = []
        for r in self.manifest["chunks"]:
            with np.load(self.root / f"aux_{r['index']:05d}.npz") as z:
                parts.append(z[name])
        return np.concatenate(parts)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """All samples loaded into memory as (x, y) (fine for the small config; ~9 kB per frame)."""
        return (np.concatenate([np.asarray(x) for x, _ in self.chunks]),
                np.concatenate([np.asarray(y) for _, y in self.chunks]))
