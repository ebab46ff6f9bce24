"""Model metadata: what a reconstructor file must say about itself so the daemon can run it safely.

Where it sits: written by the exporter (``engines/training/export.py``) and by the linear calibration
(:func:`engines.linear_engine.save_linear`); read by :func:`engines.load_engine`. In an ONNX file every field is
one ``metadata_props`` entry whose value is JSON (readable in Netron); in a ``.npz`` the whole dict is one JSON
string entry, ``metadata``. The preprocessing constants (reference frame included, base64 float32) let the daemon
build its :class:`~engines.preprocess.Preprocessor` from the model alone.
"""

from __future__ import annotations

import json
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

from engines.errors import MetadataError
from engines.preprocess import PreprocessParams

__all__ = ["METADATA_VERSION", "ModelMetadata", "code_version"]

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
        Free-form JSON (validation errors, linear-path rank, training summary, ...).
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

    def with_precision(self, precision: str) -> ModelMetadata:
        """Copy with another stored precision (one export writes fp32, fp16 and int8 files)."""
        return ModelMetadata(self.input_shape, self.n_modes, self.basis_id, self.training_data_hash,
                             self.code_version, precision, self.kind, self.preprocess, dict(self.extra))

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
