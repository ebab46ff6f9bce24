"""The "FP32 with int8 linear path" variant of an exported CNN: the direct linear path's weights in 8 bits.

Where it sits: after :func:`engines.training.export.export_onnx` (``rtc export`` writes it next to the FP32 and
FP16 files). Only the linear path's MatMul (the big ``(n_valid, rank or n_modes)`` weight, the one the CPU spends
its time streaming from memory) becomes ONNX Runtime's ``MatMulNBits`` (com.microsoft, 8 bits, blocks of
``block_size`` along K, one float scale per block, symmetric around the default zero point 128): activations
stay FP32 and ``accuracy_level`` 4 lets ORT use its int8 (VNNI/AMX) kernels where the CPU has them. The
convolutions and the dense head stay FP32: quantising them fails on small inputs because the network's output
at a flat wavefront (its anchor, up to ~16 nm) is subtracted from a large number (the project's earlier dynamic
int8 export: 0.105 median, 25.5 p99 relative error).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import helper, numpy_helper

__all__ = ["LINEAR_PATH_PREFIX", "accuracy_bound", "make_int8_sibling", "quantize_linear_path", "quantize_blocks"]

LINEAR_PATH_PREFIX = "/linear/"
"""Node-name prefix torch.onnx gives the ``linear`` submodule of :class:`engines.training.CnnReconstructor`."""


def quantize_blocks(w: np.ndarray, block_size: int) -> tuple[np.ndarray, np.ndarray]:
    """``w`` (K, N) float -> (packed uint8 (N, K_blocks, block_size), scales (N * K_blocks,) float32).

    Symmetric 8-bit per block of K: ``w ~ (q - 128) * scale`` with ``scale = max|w| / 127`` over the block
    (ORT's MatMulNBits default zero point for 8 bits is 128 when none is given). K is zero-padded to a whole
    number of blocks.
    """
    w = np.asarray(w, np.float32)
    k, n = w.shape
    blocks = -(-k // block_size)
    padded = np.zeros((blocks * block_size, n), np.float32)
    padded[:k] = w
    wb = padded.T.reshape(n, blocks, block_size)
    scale = np.abs(wb).max(axis=2) / 127.0
    scale[scale == 0] = 1.0
    q = np.clip(np.rint(wb / scale[..., None]) + 128, 0, 255).astype(np.uint8)
    return q, scale.astype(np.float32).reshape(-1)


def dequantize_blocks(q: np.ndarray, scale: np.ndarray, k: int) -> np.ndarray:
    """Inverse of :func:`quantize_blocks` (for tests and error estimates): (K, N) float32."""
    n, blocks, block_size = q.shape
    w = (q.astype(np.float32) - 128.0) * scale.reshape(n, blocks)[..., None]
    return w.reshape(n, blocks * block_size)[:, :k].T.copy()


def quantize_linear_path(src: str | Path, dst: str | Path, *, block_size: int = 32, accuracy_level: int = 4,
                         min_weights: int = 256) -> list[str]:
    """Write ``dst``: ``src`` with every linear-path MatMul of at least ``min_weights`` constant weights in 8 bits.

    Returns the names of the replaced nodes (empty: nothing to quantise, ``dst`` not written). Metadata
    properties of ``src`` are kept as they are; the caller adds the variant's own (precision, accuracy bound).
    """
    model = onnx.load(str(src))
    inits = {i.name: i for i in model.graph.initializer}
    nodes, dropped, added, replaced = [], set(), [], []
    for node in model.graph.node:
        w_name = node.input[1] if node.op_type == "MatMul" and len(node.input) == 2 else ""
        if not (node.name.startswith(LINEAR_PATH_PREFIX) and w_name in inits
                and np.prod(inits[w_name].dims) >= min_weights and len(inits[w_name].dims) == 2):
            nodes.append(node)
            continue
        w = numpy_helper.to_array(inits[w_name])
        q, scale = quantize_blocks(w, block_size)
        q_init = numpy_helper.from_array(q, f"{w_name}_int8")
        s_init = numpy_helper.from_array(scale, f"{w_name}_scales")
        nodes.append(helper.make_node(
            "MatMulNBits", [node.input[0], q_init.name, s_init.name], list(node.output), name=f"{node.name}_int8",
            domain="com.microsoft", K=int(w.shape[0]), N=int(w.shape[1]), bits=8, block_size=block_size,
            accuracy_level=accuracy_level))
        dropped.add(w_name)
        added += [q_init, s_init]
        replaced.append(node.name)
    if not replaced:
        return []
    del model.graph.node[:]
    model.graph.node.extend(nodes)
    keep = [i for i in model.graph.initializer if i.name not in dropped]
    del model.graph.initializer[:]
    model.graph.initializer.extend(keep + added)
    if not any(o.domain == "com.microsoft" for o in model.opset_import):
        model.opset_import.append(helper.make_opsetid("com.microsoft", 1))
    onnx.save(model, str(dst))
    return replaced


def accuracy_bound(measured_max: float) -> float:
    """The relative error (vs fp32) an int8-linear-path file may show at load: twice what was measured when it
    was written, at least 0.5 % (another CPU's int8 kernels round differently), at most 2 % (beyond that the
    variant is not worth its speed for a reconstructor)."""
    return float(min(max(2.0 * measured_max, 5e-3), 2e-2))


def _max_rel(a: np.ndarray, b: np.ndarray) -> float:
    a = np.asarray(a, np.float64).reshape(len(a), -1)
    b = np.asarray(b, np.float64).reshape(len(b), -1)
    return float(np.max(np.linalg.norm(a - b, axis=1) / np.maximum(np.linalg.norm(b, axis=1), 1e-12)))


def make_int8_sibling(fp32_path: str | Path, dst: str | Path, x: np.ndarray) -> dict | None:
    """Write ``dst``, the int8-linear-path variant of the FP32 file ``fp32_path`` (which must carry metadata), with
    its own metadata: precision ``int8``, ``variant_of = "fp32"``, the accuracy bound from its error on the
    preprocessed frames ``x`` (N, 4, P, P), and reference outputs on the FP32 file's reference inputs.

    Returns ``{"int8_vs_fp32": mean relative error, "int8_vs_fp32_max": max, "accuracy_bound_rel": bound}``, or
    None when the model has no linear-path MatMul to quantise (nothing written).
    """
    import onnxruntime as ort

    from engines.metadata import ReferenceOutputs, reference_rtol
    from engines.onnx_engine import OnnxEngine, write_onnx_metadata

    fp32_path, dst = Path(fp32_path), Path(dst)
    if not quantize_linear_path(fp32_path, dst):
        return None
    meta = OnnxEngine(fp32_path, provider="cpu", warmup=0).metadata
    so = ort.SessionOptions()
    so.log_severity_level = 3

    def run(path: Path, frames: np.ndarray) -> np.ndarray:
        sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        name = sess.get_inputs()[0].name
        return np.concatenate([sess.run(None, {name: np.ascontiguousarray(f[None])})[0] for f in frames])

    x = np.asarray(x, np.float32)
    y32, y8 = run(fp32_path, x), run(dst, x)
    rel = np.linalg.norm(y8 - y32, axis=1) / np.maximum(np.linalg.norm(y32, axis=1), 1e-12)
    errors = {"int8_vs_fp32": float(rel.mean()), "int8_vs_fp32_max": _max_rel(y8, y32)}
    x_ref = meta.reference.x if meta.reference is not None else x[:4]
    ref = ReferenceOutputs(np.ascontiguousarray(x_ref, np.float32), run(dst, x_ref), reference_rtol("int8"),
                           "onnxruntime CPUExecutionProvider")
    bound = accuracy_bound(errors["int8_vs_fp32_max"])
    extra = {**meta.extra, "export_errors": {**meta.extra.get("export_errors", {}), **errors}}
    write_onnx_metadata(dst, meta.with_precision("int8").with_reference(ref).with_extra(
        **extra, variant_of="fp32", accuracy_bound_rel=bound))
    return {**errors, "accuracy_bound_rel": bound}
