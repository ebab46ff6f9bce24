"""Export a trained :class:`CnnReconstructor` to ONNX (FP32, FP16, optionally int8) with metadata and validation.

Where it sits: checkpoint (``trainer.py``) -> :func:`export_onnx` -> ``model_fp32.onnx`` / ``model_fp16.onnx``
(/ ``model_int8.onnx``) + ``export_report.json`` -> :func:`engines.load_engine` in the daemon.

Choices:
- The graph has a dynamic batch axis ``N`` (the loop feeds N=1; evaluation batches) and float32 IO in every file,
  so the daemon always feeds float32. The FP16 file stores FP16 weights and computes in FP16 where the provider
  can (CUDA, TensorRT), with casts at the input and output (``keep_io_types``).
- Validation (relative rms error, mean over frames of ||a - b|| / ||b||): ORT FP32 vs torch; FP16 file vs FP32
  file as ORT CPU runs it (which measures FP16 *weight rounding* only, since the CPU provider computes in FP32);
  torch FP16 arithmetic vs FP32 (an estimate of what a GPU's FP16 execution adds); int8 vs FP32.
"""

from __future__ import annotations

import copy
import json
import subprocess
import warnings
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch

from engines.metadata import ModelMetadata
from engines.training.model import CnnReconstructor

__all__ = ["code_version", "export_onnx", "relative_rms_error"]

INPUT_NAME, OUTPUT_NAME = "wfs", "modes"


def code_version() -> str:
    """Package version plus the git commit of the working tree (``+dirty`` if modified), best effort."""
    try:
        from importlib.metadata import version

        v = version("upwfs-rtc")
    except Exception:  # not installed (running from a checkout): fall back to the source tree's version
        v = "0.1.0"
    try:
        root = Path(__file__).resolve().parents[2]
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
        if rev:
            v += f"+g{rev}" + (".dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return v


def relative_rms_error(a: np.ndarray, b: np.ndarray, eps: float = 1e-12) -> float:
    """Mean over rows of ||a - b|| / (||b|| + eps): the error of ``a`` relative to reference ``b``."""
    a = np.asarray(a, np.float64).reshape(len(a), -1)
    b = np.asarray(b, np.float64).reshape(len(b), -1)
    return float(np.mean(np.linalg.norm(a - b, axis=1) / (np.linalg.norm(b, axis=1) + eps)))


def _write_props(path: Path, meta: ModelMetadata) -> None:
    m = onnx.load(str(path))
    del m.metadata_props[:]
    onnx.helper.set_model_props(m, meta.to_props())
    m.producer_name = "upwfs-rtc"
    m.doc_string = f"CNN PWFS reconstructor {meta.input_shape} -> {meta.n_modes} modes (nm), {meta.precision}"
    onnx.save(m, str(path))


def _ort_run(path: Path, x: np.ndarray) -> np.ndarray:
    so = ort.SessionOptions()
    so.log_severity_level = 3
    s = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    return s.run(None, {INPUT_NAME: x})[0]


def export_onnx(model: CnnReconstructor, metadata: ModelMetadata, out_dir: str | Path, *,
                x_val: np.ndarray | None = None, fp16: bool = True, int8: bool = False,
                opset: int = 17) -> dict:
    """Write ``model_fp32.onnx`` (+ ``model_fp16.onnx``, ``model_int8.onnx``) and ``export_report.json``.

    Parameters
    ----------
    model : CnnReconstructor
        Trained model; put in eval mode with its f(0) anchor frozen (the caller's object is modified).
    metadata : ModelMetadata
        Written into every file (``precision`` set per file; validation errors added to ``extra``).
    out_dir : str or Path
        Created if needed.
    x_val : (N, 4, P, P) float32, optional
        Validation frames (preprocessed); default 16 seeded standard-normal frames.
    fp16, int8 : bool
        Also write the FP16 file / an int8 dynamically quantized (MatMul/Gemm weights) file.
    opset : int
        ONNX opset.

    Returns
    -------
    dict
        ``files`` (precision -> path), ``errors`` (relative rms errors, see the module docstring),
        ``input_shape``, ``n_modes``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    model.eval()
    model.freeze_anchor()
    shape = tuple(model.input_shape)
    if x_val is None:
        x_val = np.random.default_rng(0).standard_normal((16, *shape)).astype(np.float32)
    x_val = np.array(x_val, np.float32, order="C")  # own writable copy (may come from a memory map)
    with torch.no_grad():
        y_torch = model(torch.from_numpy(x_val)).numpy()
    files: dict[str, str] = {}
    errors: dict[str, float] = {}
    p32 = out_dir / "model_fp32.onnx"
    with torch.no_grad(), warnings.catch_warnings():
        # the TorchScript exporter is deprecated but exports this plain conv/matmul graph exactly (checked below)
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(model, torch.zeros(1, *shape), str(p32), input_names=[INPUT_NAME],
                          output_names=[OUTPUT_NAME], dynamic_axes={INPUT_NAME: {0: "N"}, OUTPUT_NAME: {0: "N"}},
                          opset_version=opset, dynamo=False)
    y32 = _ort_run(p32, x_val)
    errors["ort_fp32_vs_torch"] = relative_rms_error(y32, y_torch)
    files["fp32"] = str(p32)
    if fp16:
        from onnxruntime.transformers.float16 import convert_float_to_float16

        p16 = out_dir / "model_fp16.onnx"
        m16 = convert_float_to_float16(onnx.load(str(p32)), keep_io_types=True)
        onnx.save(m16, str(p16))
        errors["fp16_weights_vs_fp32"] = relative_rms_error(_ort_run(p16, x_val), y32)
        try:  # a copy: .half() rounds the weights in place
            with torch.no_grad():
                y_half = copy.deepcopy(model).half()(torch.from_numpy(x_val).half()).float().numpy()
            errors["fp16_arithmetic_vs_fp32_torch"] = relative_rms_error(y_half, y_torch)
        except RuntimeError:  # half kernels missing on this torch build: estimate not available
            pass
        files["fp16"] = str(p16)
    if int8:
        from onnxruntime.quantization import QuantType, quantize_dynamic

        p8 = out_dir / "model_int8.onnx"
        quantize_dynamic(str(p32), str(p8), weight_type=QuantType.QInt8, per_channel=True,
                         op_types_to_quantize=["MatMul", "Gemm"], extra_options={"MatMulConstBOnly": True})
        errors["int8_vs_fp32"] = relative_rms_error(_ort_run(p8, x_val), y32)
        files["int8"] = str(p8)
    extra = dict(metadata.extra)
    extra.update({"export_errors": errors, "model_config": model.config,
                  "linear_truncation_error": model.linear.truncation_error})
    base = ModelMetadata(metadata.input_shape, metadata.n_modes, metadata.basis_id, metadata.training_data_hash,
                         metadata.code_version, "fp32", "cnn", metadata.preprocess, extra)
    for prec, path in files.items():
        _write_props(Path(path), base.with_precision(prec))
    report = {"files": files, "errors": errors, "input_shape": list(shape), "n_modes": model.n_modes,
              "n_validation_frames": len(x_val)}
    (out_dir / "export_report.json").write_text(json.dumps(report, indent=2))
    return report
