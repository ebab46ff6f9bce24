"""Model metadata: what a reconstructor file must say about itself so the daemon can run it safely.

Where it sits: written by the exporter (``engines/training/export.py``) and by the linear calibration
(:func:`engines.linear_engine.save_linear`); read by :func:`engines.load_engine`. In an ONNX file every field is
one ``metadata_props`` entry whose value is JSON (readable in Netron); in a ``.npz`` the whole dict is one JSON
string entry, ``metadata``. The preprocessing constants (reference frame included, base64 float32) let the daemon
build its :class:`~engines.preprocess.Preprocessor` from the model alone, and the reference outputs
(:class:`ReferenceOutputs`: a few input frames and what this very file computes for them) let it check, at
startup and at every swap, that the file it loaded computes what the exporter saw.
"""

from __future__ import annotations

import json
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from engines.errors import MetadataError
from engines.preprocess import PreprocessParams, _b64, _unb64

__all__ = ["METADATA_VERSION", "ModelMetadata", "ReferenceOutputs", "REFERENCE_FRAMES", "code_version",
           "default_reference_inputs", "reference_rtol"]

REFERENCE_FRAMES = 4
"""Input frames in a model file's reference set (a few: the check runs at every startup and swap)."""


def default_reference_inputs(input_shape: tuple[int, int, int], n: int = REFERENCE_FRAMES,
                             seed: int = 0) -> np.ndarray:
    """Reference inputs when no real frames are at hand: a zero frame, then seeded N(0, 1) frames.

    Real preprocessed frames (the exporter's validation frames) are better for a CNN: they exercise it where it
    works; any input checks a linear reconstructor.
    """
    x = np.random.default_rng(seed).standard_normal((n, *input_shape)).astype(np.float32)
    x[0] = 0.0
    return x


def reference_rtol(precision: str) -> float:
    """Relative tolerance of the reference check of a file storing ``precision`` weights (see ReferenceOutputs)."""
    return 1e-3 if precision == "fp32" else 2e-2


@dataclass(frozen=True)
class ReferenceOutputs:
    """A few engine inputs and the outputs the file's own runtime computed for them when it was written.

    Parameters
    ----------
    x : float32 (N, 4, P, P)
        Preprocessed input frames.
    y : float32 (N, n_modes)
        Outputs, nm.
    rtol : float
        Tolerance of a check, relative to ``max |y|``: what another provider or thread count may change
        (fp32: 1e-3, TF32 on a GPU included; fp16/int8 files: 2e-2). The checker adds its own absolute ``atol``.
    computed_by : str
        Runtime that computed ``y`` (e.g. ``"onnxruntime CPUExecutionProvider"``, ``"numpy"``).
    """

    x: np.ndarray
    y: np.ndarray
    rtol: float = 1e-3
    computed_by: str = ""

    def to_dict(self) -> dict:
        """JSON-ready form (arrays as base64 float32)."""
        return {"x": _b64(np.asarray(self.x, np.float32)), "y": _b64(np.asarray(self.y, np.float32)),
                "rtol": float(self.rtol), "computed_by": self.computed_by}

    @classmethod
    def from_dict(cls, d: dict) -> ReferenceOutputs:
        """Inverse of :meth:`to_dict`; raises KeyError/ValueError/TypeError on a malformed dict."""
        x, y = _unb64(d["x"]).astype(np.float32), _unb64(d["y"]).astype(np.float32)
        if x.ndim != 4 or y.ndim != 2 or x.shape[0] != y.shape[0]:
            raise ValueError(f"reference x {x.shape} / y {y.shape} must be (N, 4, P, P) / (N, n_modes)")
        return cls(x, y, float(d.get("rtol", 1e-3)), str(d.get("computed_by", "")))

METADATA_VERSION = 1
_REQUIRED = ("input_shape", "n_modes", "basis_id", "training_data_hash", "code_version", "precision")


@dataclass(frozen=True)
class ModelMetadata:
    """Self-description of a model file.

    Parameters
    ----------
    input_shape : (4, P, P)
        Engine input shape (channels, pixels, pixels).
    n_modes : int
        Output length; coefficients in nm rms of an orthonormal basis.
    basis_id : str
        Identifier of the modal basis (e.g. ``"small-fourier-150-v1"``); the daemon refuses a model whose basis
        differs from its config's.
    training_data_hash : str
        Hash of the training-data manifest (or of the interaction matrix for a linear reconstructor).
    code_version : str
        Package version (+ git commit) that produced the file.
    precision : str
        Precision of the stored weights: ``"fp32"``, ``"fp16"`` or ``"int8"``.
    kind : str
        ``"cnn"`` or ``"linear"``.
    preprocess : PreprocessParams, optional
        Preprocessing constants the model was trained with.
    extra : dict
        Free-form JSON (validation errors, linear-path rank, training summary, ...). ``extra["sensor"]``:
        ``"unmodulated"`` or ``"modulated"``, the wavefront sensor the model reconstructs (the daemon refuses a
        model of the other one).
    reference : ReferenceOutputs, optional
        Reference inputs/outputs of this file (written by the exporter, :func:`engines.save_linear` and
        :func:`engines.add_reference_outputs`).
    """

    input_shape: tuple[int, int, int]
    n_modes: int
    basis_id: str
    training_data_hash: str
    code_version: str
    precision: str = "fp32"
    kind: str = "cnn"
    preprocess: PreprocessParams | None = None
    extra: dict = field(default_factory=dict)
    reference: ReferenceOutputs | None = None

    @property
    def sensor(self) -> str:
        """``extra["sensor"]`` when it is "unmodulated" or "modulated", else "" (not declared)."""
        s = self.extra.get("sensor", "")
        return s if s in ("unmodulated", "modulated") else ""

    def with_precision(self, precision: str) -> ModelMetadata:
        """Copy with another stored precision (one export writes fp32, fp16 and int8 files); no reference set
        (each file gets its own)."""
        return ModelMetadata(self.input_shape, self.n_modes, self.basis_id, self.training_data_hash,
                             self.code_version, precision, self.kind, self.preprocess, dict(self.extra))

    def with_reference(self, reference: ReferenceOutputs | None) -> ModelMetadata:
        """Copy with this reference set."""
        return ModelMetadata(self.input_shape, self.n_modes, self.basis_id, self.training_data_hash,
                             self.code_version, self.precision, self.kind, self.preprocess, dict(self.extra),
                             reference)

    def with_extra(self, **items: object) -> ModelMetadata:
        """Copy with ``items`` added to :attr:`extra`."""
        return ModelMetadata(self.input_shape, self.n_modes, self.basis_id, self.training_data_hash,
                             self.code_version, self.precision, self.kind, self.preprocess,
                             {**self.extra, **items}, self.reference)

    def to_props(self) -> dict[str, str]:
        """One string (JSON) per field, for ONNX ``metadata_props``."""
        return {
            "metadata_version": json.dumps(METADATA_VERSION),
            "input_shape": json.dumps(list(self.input_shape)),
            "n_modes": json.dumps(self.n_modes),
            "basis_id": json.dumps(self.basis_id),
            "training_data_hash": json.dumps(self.training_data_hash),
            "code_version": json.dumps(self.code_version),
            "precision": json.dumps(self.precision),
            "kind": json.dumps(self.kind),
            "preprocess": json.dumps(None if self.preprocess is None else self.preprocess.to_dict()),
            "extra": json.dumps(self.extra),
            "reference": json.dumps(None if self.reference is None else self.reference.to_dict()),
        }

    @classmethod
    def from_props(cls, props: dict[str, str], source: str = "model") -> ModelMetadata:
        """Parse ONNX ``metadata_props`` (ORT's ``custom_metadata_map``).

        Raises
        ------
        MetadataError
            A required entry is missing or does not parse; the message names the entry and the file.
        """
        missing = [k for k in _REQUIRED if k not in props]
        if missing:
            raise MetadataError(f"{source}: missing metadata {', '.join(missing)}; re-export it with `rtc export` "
                                "(or engines.training.export_onnx) so the file carries its metadata")
        values = {}
        for key, text in props.items():
            try:
                values[key] = json.loads(text)
            except json.JSONDecodeError as exc:
                raise MetadataError(f"{source}: metadata entry {key!r} is not JSON ({exc})") from None
        return cls.from_dict(values, source)

    def to_json(self) -> str:
        """The whole metadata as one JSON string (the ``.npz`` entry)."""
        return json.dumps({k: json.loads(v) for k, v in self.to_props().items()})

    @classmethod
    def from_json(cls, text: str, source: str = "model") -> ModelMetadata:
        """Inverse of :meth:`to_json`; raises MetadataError."""
        try:
            values = json.loads(text)
        except json.JSONDecodeError as exc:
            raise MetadataError(f"{source}: metadata is not JSON ({exc})") from None
        if not isinstance(values, dict):
            raise MetadataError(f"{source}: metadata must be a JSON object")
        missing = [k for k in _REQUIRED if k not in values]
        if missing:
            raise MetadataError(f"{source}: missing metadata {', '.join(missing)}; save it with "
                                "engines.save_linear(...) or re-export")
        return cls.from_dict(values, source)

    @classmethod
    def from_dict(cls, v: dict, source: str = "model") -> ModelMetadata:
        """Build from already-decoded JSON values; raises MetadataError on a bad value."""
        try:
            shape = tuple(int(s) for s in v["input_shape"])
            if len(shape) != 3 or shape[0] != 4:
                raise ValueError(f"input_shape must be (4, P, P), got {shape}")
            pre = v.get("preprocess")
            ref = v.get("reference")
            return cls(
                input_shape=shape,  # type: ignore[arg-type]
                n_modes=int(v["n_modes"]),
                basis_id=str(v["basis_id"]),
                training_data_hash=str(v["training_data_hash"]),
                code_version=str(v["code_version"]),
                precision=str(v.get("precision", "fp32")),
                kind=str(v.get("kind", "cnn")),
                preprocess=None if pre is None else PreprocessParams.from_dict(pre),
                extra=dict(v.get("extra") or {}),
                reference=None if ref is None else ReferenceOutputs.from_dict(ref),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise MetadataError(f"{source}: bad metadata ({type(exc).__name__}: {exc})") from None


def code_version() -> str:
    """The ``code_version`` every model file records: package version, plus the git commit of the source tree
    when it is a checkout (``0.1.0+g1234abc``, ``.dirty`` when tracked files are modified)."""
    from importlib import metadata

    try:
        version = metadata.version("upwfs-rtc")
    except metadata.PackageNotFoundError:
        version = "0+unknown"
    root = Path(__file__).resolve().parents[1]
    try:
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return version
    return f"{version}+g{rev}" + (".dirty" if dirty else "") if rev else version
