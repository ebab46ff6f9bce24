"""`OnnxEngine`: the CNN reconstructor on ONNX Runtime, tuned for one-frame, low-latency inference.

Where it sits: preprocessed frame (4, P, P) -> :meth:`OnnxEngine.run` -> modes (n_modes,) nm -> controller.
Providers are tried TensorRT -> CUDA -> CPU (override with ``provider=``). Inputs and outputs are bound once to
preallocated CPU buffers (IO binding), so a call is one copy in, one ``run_with_iobinding`` and one copy out.

``precision_executed`` is measured, not assumed: at load time one profiled run records the input dtypes of every
compute-heavy node (Conv, MatMul, Gemm and their fused / integer forms). ONNX Runtime's CPU provider has no FP16
Conv/MatMul kernels on x86, so it inserts casts and constant-folds FP16 initializers back to FLOAT: an FP16 file
then reports ``"fp32 (fp16 model upcast by CPUExecutionProvider)"`` rather than claiming FP16.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
from pathlib import Path

import numpy as np
import onnxruntime as ort

from engines.errors import InputShapeError, MetadataError, ModelFileError, ProviderError
from engines.metadata import ModelMetadata

__all__ = ["OnnxEngine", "resolve_provider", "session_options", "write_onnx_metadata"]

log = logging.getLogger(__name__)

_ALIASES = {
    "tensorrt": "TensorrtExecutionProvider",
    "trt": "TensorrtExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "cpu": "CPUExecutionProvider",
}
_ORDER = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")
_HEAVY = {"Conv", "ConvTranspose", "MatMul", "Gemm", "FusedConv", "FusedMatMul", "FusedGemm", "MatMulInteger",
          "ConvInteger", "QLinearConv", "QLinearMatMul", "DynamicQuantizeMatMul", "MatMulIntegerToFloat",
          "NhwcFusedConv", "QGemm", "MatMulNBits"}
_INT8_OPS = {"MatMulInteger", "ConvInteger", "QLinearConv", "QLinearMatMul", "DynamicQuantizeMatMul",
             "MatMulIntegerToFloat", "QGemm", "MatMulNBits"}
_WEIGHT_ONLY_OPS = {"MatMulNBits"}
"""Quantized weights, float activations: ORT dequantizes blocks on the fly (or runs int8 kernels at accuracy level 4)."""
_DTYPE = {"float": "fp32", "float16": "fp16", "bfloat16": "bf16", "int8": "int8", "uint8": "int8"}


def resolve_provider(provider: str = "auto") -> str:
    """Map "auto" / "tensorrt" / "cuda" / "cpu" / a full name to an available ORT provider name.

    Raises
    ------
    ProviderError
        The provider is not in ``onnxruntime.get_available_providers()`` (install onnxruntime-gpu for CUDA/TRT).
    """
    available = ort.get_available_providers()
    if provider == "auto":
        return next(p for p in _ORDER if p in available or p == "CPUExecutionProvider")
    name = _ALIASES.get(provider.lower(), provider)
    if name not in available:
        raise ProviderError(f"provider {provider!r} ({name}) not available; this onnxruntime has "
                            f"{', '.join(available)} (CUDA/TensorRT need the onnxruntime-gpu package)")
    return name


def session_options(threads: int | None = None, spin: bool = True) -> ort.SessionOptions:
    """Session options for single-frame latency on a small CPU.

    Parameters
    ----------
    threads : int, optional
        Intra-op threads; default ``min(2, cpu_count)`` (measured: the 4x64x64 models gain ~1.5x from 2 threads).
    spin : bool
        Let pool threads spin between calls (lower latency at 2 kHz, but burns a core; turn off on shared hosts).
    """
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads or min(2, os.cpu_count() or 1)
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
    # tiny-aberration inputs (1 nm) make denormal activations; flushing them avoids a 10-100x slow path
    so.add_session_config_entry("session.set_denormal_as_zero", "1")
    so.log_severity_level = 3
    return so


def write_onnx_metadata(path: str | Path, meta: ModelMetadata) -> None:
    """Replace the ``metadata_props`` of an ONNX file with ``meta`` (atomically: temporary file, rename).

    Needs the ``onnx`` package (``train`` extra); the daemon never calls this.

    Raises
    ------
    ModelFileError
        ``onnx`` is not installed, or the file does not parse.
    """
    try:
        import onnx
    except ImportError:
        raise ModelFileError("writing ONNX metadata needs the onnx package (pip install -e '.[train]')") from None
    path = Path(path)
    try:
        m = onnx.load(str(path))
    except Exception as exc:  # DecodeError and friends: no common base
        raise ModelFileError(f"{path}: not a loadable ONNX model ({type(exc).__name__}: {exc})") from None
    del m.metadata_props[:]
    onnx.helper.set_model_props(m, meta.to_props())
    m.producer_name = "upwfs-rtc"
    m.doc_string = f"CNN PWFS reconstructor {meta.input_shape} -> {meta.n_modes} modes (nm), {meta.precision}"
    tmp = path.with_name(f".{path.name}.tmp")
    onnx.save(m, str(tmp))
    tmp.replace(path)


class OnnxEngine:
    """ONNX Runtime engine with IO binding; satisfies :class:`engines.Engine`.

    Parameters
    ----------
    path : str or Path
        ``.onnx`` file with metadata (see :class:`~engines.metadata.ModelMetadata`).
    provider : str
        "auto" (TensorRT -> CUDA -> CPU), "tensorrt", "cuda", "cpu" or a full provider name.
    precision : str
        "auto" (what the file holds), or the stored precision you expect ("fp32", "fp16", "int8"); asking "fp16"
        of an fp32 file is allowed only on TensorRT (it enables ``trt_fp16_enable``).
    threads : int, optional
        Intra-op threads (see :func:`session_options`).
    warmup : int
        Calls made at load time so the first real frame does not pay for allocations / kernel selection.
    spin : bool
        Thread spinning (see :func:`session_options`).

    Raises
    ------
    ModelFileError, MetadataError, ProviderError
    """

    def __init__(self, path: str | Path, provider: str = "auto", precision: str = "auto", *,
                 threads: int | None = None, warmup: int = 20, spin: bool = True) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise ModelFileError(f"{self.path}: no such ONNX file")
        name = resolve_provider(provider)
        self._options = session_options(threads, spin)
        self._sess = self._open(name, precision_hint=precision)
        try:
            props = self._sess.get_modelmeta().custom_metadata_map
        except Exception as exc:  # ORT binding errors have no common base; re-raised typed
            raise ModelFileError(f"{self.path}: cannot read model metadata ({exc})") from None
        self.metadata: ModelMetadata = ModelMetadata.from_props(props, str(self.path))
        if precision not in ("auto", self.metadata.precision) and not (
                precision == "fp16" and name == "TensorrtExecutionProvider"):
            raise ProviderError(f"{self.path}: file stores {self.metadata.precision} weights, asked for {precision}; "
                                f"load model_{precision}.onnx instead (or precision='auto')")
        self.input_shape: tuple[int, int, int] = self.metadata.input_shape
        self.n_modes: int = self.metadata.n_modes
        self._check_io()
        self.provider: str = self._sess.get_providers()[0]
        self._x = np.zeros((1, *self.input_shape), np.float32)
        self._y = np.zeros((1, self.n_modes), np.float32)
        self._io = self._sess.io_binding()
        self._io.bind_input(self._in_name, "cpu", 0, np.float32, self._x.shape, self._x.ctypes.data)
        self._io.bind_output(self._out_name, "cpu", 0, np.float32, self._y.shape, self._y.ctypes.data)
        self.precision_executed: str = self._probe_precision()
        for _ in range(max(0, warmup)):
            self._sess.run_with_iobinding(self._io)

    def _open(self, name: str, precision_hint: str, options: ort.SessionOptions | None = None):
        providers: list = []
        if name == "TensorrtExecutionProvider":
            cache = Path(tempfile.gettempdir()) / "upwfs_trt_cache"
            cache.mkdir(exist_ok=True)
            providers.append((name, {"trt_fp16_enable": precision_hint in ("fp16", "auto"),
                                     "trt_engine_cache_enable": True, "trt_engine_cache_path": str(cache)}))
        if name in ("TensorrtExecutionProvider", "CUDAExecutionProvider"):
            providers.append(("CUDAExecutionProvider", {"cudnn_conv_algo_search": "EXHAUSTIVE"}))
        providers.append("CPUExecutionProvider")
        self._trt_fp16 = name == "TensorrtExecutionProvider" and precision_hint in ("fp16", "auto")
        try:
            return ort.InferenceSession(str(self.path), options or self._options, providers=providers)
        except Exception as exc:  # InvalidProtobuf, Fail, InvalidGraph, ...: all mean an unusable file
            raise ModelFileError(f"{self.path}: not a loadable ONNX model ({type(exc).__name__}: {exc}); "
                                 "re-export it with `rtc export`") from None

    def _check_io(self) -> None:
        ins, outs = self._sess.get_inputs(), self._sess.get_outputs()
        if len(ins) != 1 or len(outs) != 1:
            raise MetadataError(f"{self.path}: expected one input and one output, got {len(ins)} and {len(outs)}")
        i, o = ins[0], outs[0]
        if i.type != "tensor(float)" or o.type != "tensor(float)":
            raise MetadataError(f"{self.path}: IO must be float32 (got {i.type} -> {o.type}); export with float IO")
        if [d for d in i.shape[1:]] != list(self.input_shape) or o.shape[-1] != self.n_modes:
            raise MetadataError(f"{self.path}: graph IO {i.shape} -> {o.shape} disagrees with metadata "
                                f"input_shape {self.input_shape}, n_modes {self.n_modes}")
        self._in_name, self._out_name = i.name, o.name
        self._batch_dynamic = not isinstance(i.shape[0], int)

    def _probe_precision(self) -> str:
        """One profiled run: which dtype does each heavy node actually compute in, on which provider?"""
        with tempfile.TemporaryDirectory() as tmp:
            so = session_options(self._options.intra_op_num_threads)
            so.enable_profiling = True
            so.profile_file_prefix = str(Path(tmp) / "probe")
            sess = self._open(self.provider, "fp16" if self._trt_fp16 else "fp32", so)
            sess.run(None, {self._in_name: self._x})
            events = json.loads(Path(sess.end_profiling()).read_text())
        kinds: dict[str, int] = {}
        int8_ops: set[str] = set()
        providers = set()
        for ev in events:
            args = ev.get("args", {})
            if ev.get("cat") != "Node" or not ev.get("name", "").endswith("kernel_time"):
                continue
            providers.add(args.get("provider", ""))
            if args.get("op_name") in _HEAVY and args.get("input_type_shape"):
                # quantized ops report float data inputs (they quantize internally): classify by op name
                types = {_DTYPE.get(t, t) for d in args["input_type_shape"][:2] for t in d}
                quantized = args["op_name"] in _INT8_OPS or "int8" in types
                if quantized:
                    int8_ops.add(args["op_name"])
                kind = "int8" if quantized else "fp16" if "fp16" in types else min(types)
                kinds[kind] = kinds.get(kind, 0) + 1
        stored = self.metadata.precision
        if "TensorrtExecutionProvider" in providers:
            return "fp16 (TensorRT fp16 enabled, per-layer choice)" if self._trt_fp16 else "fp32 (TensorRT)"
        if not kinds:
            return stored
        if "int8" in kinds and int8_ops <= _WEIGHT_ONLY_OPS:
            return (f"fp32 convolutions + {kinds['int8']} MatMulNBits (int8 weights, dense layers; activations "
                    f"quantised per block where the CPU has int8 kernels)")
        if "int8" in kinds:
            return f"int8 ({kinds['int8']} quantized ops, rest fp32)"
        if set(kinds) == {"fp32"}:
            return f"fp32 (fp16 model upcast by {self.provider})" if stored == "fp16" else "fp32"
        if set(kinds) == {"fp16"}:
            return "fp16"
        n = sum(kinds.values())
        return "mixed (" + ", ".join(f"{k} {v}/{n} ops" for k, v in sorted(kinds.items())) + ")"

    def _check_x(self, x: np.ndarray) -> None:
        if x.dtype != np.float32 or (x.shape != self.input_shape and x.shape != self._x.shape):
            raise InputShapeError(f"{self.path.name}: input must be float32 {self.input_shape}, got {x.dtype} "
                                  f"{x.shape}; preprocess the frame with the model's PreprocessParams")

    def run(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Reconstruct one preprocessed frame.

        Parameters
        ----------
        x : (4, P, P) or (1, 4, P, P) float32
        out : (n_modes,) float32, optional
            Destination (no allocation when given).

        Returns
        -------
        (n_modes,) float32, nm rms per mode

        Raises
        ------
        InputShapeError
        """
        self._check_x(x)
        np.copyto(self._x, x.reshape(self._x.shape))
        self._sess.run_with_iobinding(self._io)
        if out is None:
            return self._y[0].copy()
        if out.shape != (self.n_modes,) or out.dtype != np.float32:
            raise InputShapeError(f"out must be float32 ({self.n_modes},), got {out.dtype} {out.shape}")
        np.copyto(out, self._y[0])
        return out

    @property
    def input_buffer(self) -> np.ndarray:
        """The (4, P, P) float32 array IO binding reads: fill it, then :meth:`run_bound` (no input copy)."""
        return self._x[0]

    def run_bound(self, out: np.ndarray) -> np.ndarray:
        """:meth:`run` on what :attr:`input_buffer` holds, into ``out`` ((n_modes,) float32, not checked)."""
        self._sess.run_with_iobinding(self._io)
        np.copyto(out, self._y[0])
        return out

    def run_batch(self, x: np.ndarray) -> np.ndarray:
        """Reconstruct a stack (N, 4, P, P) float32 -> (N, n_modes) float32 (offline evaluation, not the loop)."""
        if x.ndim != 4 or x.shape[1:] != self.input_shape or x.dtype != np.float32:
            raise InputShapeError(f"run_batch expects float32 (N, {self.input_shape}), got {x.dtype} {x.shape}")
        if self._batch_dynamic:
            return self._sess.run(None, {self._in_name: x})[0]
        return np.stack([self.run(xi) for xi in x])

    def __repr__(self) -> str:
        return (f"OnnxEngine({self.path.name}, {self.input_shape} -> {self.n_modes}, provider={self.provider}, "
                f"precision_executed={self.precision_executed!r})")
