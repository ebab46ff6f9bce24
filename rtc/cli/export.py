"""``rtc export CHECKPOINT --out DIR``: trained checkpoint -> ONNX FP32 + FP16 (+ int8) with metadata, validated.

``rtc export --int8-of X_fp32.onnx`` (re)writes the int8 sibling ``X_int8.onnx`` of an exported FP32 file.

Where it sits: after ``rtc train`` (which writes ``checkpoint_best.pt``), before the daemon's ``load_engine(DIR)``.
Validation frames come from ``--data`` (a training dataset directory; the last chunk's first ``--n-val`` frames)
or are seeded random frames. The errors (relative rms) are printed, stored in ``DIR/export_report.json`` and in
each file's metadata. Exit 1 if FP16 vs FP32 exceeds ``--fp16-tol`` or ORT vs torch exceeds ``--ort-tol``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rtc export", description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", type=Path, nargs="?", help="checkpoint .pt written by rtc train")
    p.add_argument("--out", type=Path, help="output directory (model_fp32.onnx, model_fp16.onnx, ...)")
    p.add_argument("--int8-of", type=Path, metavar="X_fp32.onnx",
                   help="instead: write X_int8.onnx next to this FP32 file (validation frames from --data, else "
                        "drawn from the simulator its metadata names)")
    p.add_argument("--data", type=Path, help="dataset directory for validation frames")
    p.add_argument("--n-val", type=int, default=256, help="validation frames (default 256)")
    p.add_argument("--int8", action="store_true",
                   help="also write model_int8.onnx: fp32 convolutions, the linear path and the (centred) head in 8 "
                        "bits (MatMulNBits), picked on the CPU when it is faster and within its stored accuracy "
                        "bound there")
    p.add_argument("--no-fp16", action="store_true", help="skip the FP16 file")
    p.add_argument("--fp16-tol", type=float, default=2e-3, help="max FP16-vs-FP32 relative rms error (2e-3)")
    p.add_argument("--ort-tol", type=float, default=1e-5, help="max ORT-vs-torch relative rms error (1e-5)")
    return p


def _int8_of(args) -> int:
    from rtc.offline.ship import remake_int8

    if not args.int8_of.is_file():
        print(f"rtc export: {args.int8_of}: no such file", file=sys.stderr)
        return 2
    x = None
    if args.data is not None:
        from engines.training import ChunkDataset

        x = np.asarray(ChunkDataset(args.data).chunks[-1][0][:args.n_val], np.float32)
    try:
        print(f"rtc export: quantising {args.int8_of.name} ({args.n_val} validation frames) ...", file=sys.stderr,
              flush=True)
        print(json.dumps(remake_int8(args.int8_of, x, args.n_val), indent=2))
    except (ValueError, OSError) as exc:
        print(f"rtc export: {exc}", file=sys.stderr)
        return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    if args.int8_of is not None:
        return _int8_of(args)
    if args.checkpoint is None or args.out is None:
        parser.error("give CHECKPOINT and --out (or --int8-of X_fp32.onnx)")
    from engines.errors import EngineError
    from engines.metadata import ModelMetadata, code_version
    from engines.training import (
        ChunkDataset,
        export_onnx,
        load_checkpoint,
    )

    if not args.checkpoint.is_file():
        print(f"rtc export: {args.checkpoint}: no such checkpoint (rtc train writes checkpoint_best.pt)",
              file=sys.stderr)
        return 2
    try:
        model, meta, ckpt = load_checkpoint(args.checkpoint)
    except (EngineError, KeyError, RuntimeError, OSError) as exc:
        print(f"rtc export: {args.checkpoint}: cannot load checkpoint ({exc})", file=sys.stderr)
        return 1
    if meta is None:
        meta = ModelMetadata(tuple(model.input_shape), model.n_modes, "unknown", ckpt.get("data_hash", "unknown"),
                             code_version(), "fp32", "cnn")
        print("rtc export: warning: checkpoint has no metadata (basis_id 'unknown', no preprocessing constants)",
              file=sys.stderr)
    meta = ModelMetadata(meta.input_shape, meta.n_modes, meta.basis_id, meta.training_data_hash, code_version(),
                         "fp32", "cnn", meta.preprocess,
                         {**meta.extra, "checkpoint_epoch": ckpt.get("epoch"),
                          "val_loss": min((h["val_loss"] for h in ckpt.get("history", [])), default=None)})
    x_val = None
    if args.data is not None:
        try:
            x = ChunkDataset(args.data).chunks[-1][0]
        except (FileNotFoundError, ValueError) as exc:
            print(f"rtc export: {exc}", file=sys.stderr)
            return 2
        x_val = np.asarray(x[:args.n_val], np.float32)
    report = export_onnx(model, meta, args.out, x_val=x_val, fp16=not args.no_fp16, int8=args.int8)
    print(json.dumps(report, indent=2))
    errs = report["errors"]
    failed = errs["ort_fp32_vs_torch"] > args.ort_tol or errs.get("fp16_weights_vs_fp32", 0.0) > args.fp16_tol
    if failed:
        print(f"rtc export: validation failed (ort tol {args.ort_tol}, fp16 tol {args.fp16_tol})", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
