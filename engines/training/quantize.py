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

__all__ = ["LINEAR_PATH_PREFIX", "quantize_linear_path", "quantize_blocks"]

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
                         min_weights: int = 4096) -> list[str]:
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
