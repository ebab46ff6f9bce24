"""``rtc bench engine``: latency of every engine x precision x provider vs the dense MVM of the same size.

Where it sits: a developer tool beside the engines. For each size (``small`` 4x24x24 -> 150 modes, ``magaox``
4x64x64 -> 1563 modes) it builds untrained-but-representative models on the fly (random weights of the shipped
architecture, low-rank linear path at MagAO-X size; needs torch + onnx, the ``train`` extra), exports them like
``rtc export``, loads them through :func:`engines.load_engine` and times single-frame ``run(x, out)`` calls. In the
same run: the dense MVM of the full 4P^2 input (numpy float32 and an ORT MatMul) and the LinearEngine.
``--model PATH[@PRECISION]`` adds real model files / export directories, timed together in interleaved blocks on
one of their own stored reference frames (compare them with each other, not with the sequential rows). Output: a table (machine, versions, settings) and,
with ``--json PATH``, one object per case: case, size, provider, precision_executed, median_us, p99_us, max_us.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from engines.preprocess import input_valid_mask
from rtc.bench.machine import describe, header_lines

__all__ = ["SIZES", "main", "time_engine"]

# size -> (input shape, n_modes, model config of the CNN at that size)
SIZES = {
    "small": ((4, 24, 24), 150, {"rank": None, "widths": [8, 16, 32], "head_level": 1, "head_channels": 4}),
    "magaox": ((4, 64, 64), 1563, {"rank": 256, "widths": [8, 16, 32, 32], "head_level": 2, "head_channels": 4}),
}


def _stats(ns: np.ndarray) -> dict:
    us = ns / 1e3
    return {"median_us": round(float(np.median(us)), 1), "p99_us": round(float(np.percentile(us, 99)), 1),
            "max_us": round(float(us.max()), 1), "n": int(us.size)}


def time_engine(fn, x: np.ndarray, out: np.ndarray, iters: int) -> dict:
    """Median / p99 / max µs of ``fn(x, out)`` over ``iters`` calls after ``iters // 10`` warm-up calls."""
    for _ in range(max(10, iters // 10)):
        fn(x, out)
    ns = np.empty(iters, np.int64)
    clock = time.perf_counter_ns
    for i in range(iters):
        t0 = clock()
        fn(x, out)
        ns[i] = clock() - t0
    return _stats(ns)


def time_interleaved(calls: list, iters: int, block: int = 100) -> list[dict]:
    """:func:`time_engine` for several ``(fn, x, out)`` at once, in alternating blocks of ``block`` calls (the
    order rotating per block), so that the load of a shared machine falls on every case alike."""
    for fn, x, out in calls:
        for _ in range(max(10, iters // 10)):
            fn(x, out)
    ns = [np.empty(iters, np.int64) for _ in calls]
    clock = time.perf_counter_ns
    done, turn = 0, 0
    while done < iters:
        n = min(block, iters - done)
        for j in range(len(calls)):
            k = (j + turn) % len(calls)
            fn, x, out = calls[k]
            for i in range(done, done + n):
                t0 = clock()
                fn(x, out)
                ns[k][i] = clock() - t0
        done += n
        turn += 1
    return [_stats(v) for v in ns]


def _build_cnn(size: str, out_dir: Path, seed: int) -> dict:
    import torch

    from engines.metadata import ModelMetadata
    from engines.training import CnnReconstructor, export_onnx

    shape, n_modes, cfg = SIZES[size]
    torch.manual_seed(seed)
    model = CnnReconstructor.from_config({"input_shape": list(shape), "n_modes": n_modes, **cfg},
                                         input_valid_mask(shape))
    with torch.no_grad():  # representative magnitudes: random everything (also the zero-initialised head)
        for p in model.parameters():
            p.normal_(0.0, 0.05)
    meta = ModelMetadata(shape, n_modes, f"bench-{size}", "none", "bench", "fp32", "cnn")
    return export_onnx(model, meta, out_dir, fp16=True, int8=True)


@contextlib.contextmanager
def _quiet_stderr(log_path: Path):
    """Send fd 2 (Python logging and ONNX Runtime's C++ log alike) to ``log_path`` while models are built, so
    exporter and quantizer messages never land inside the table."""
    sys.stderr.flush()
    saved = os.dup(2)
    with open(log_path, "ab") as f:
        os.dup2(f.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)


def _build_models(sizes: list[str], tmp: Path, seed: int) -> dict[str, dict]:
    """Export the on-the-fly CNN of every size before timing; returns size -> export report (absent: skipped)."""
    log_path = tmp / "build.log"
    built: dict[str, dict] = {}
    for size in sizes:
        try:
            with _quiet_stderr(log_path):
                built[size] = _build_cnn(size, tmp / f"cnn_{size}", seed)
        except ImportError as exc:
            print(f"(no on-the-fly CNN at {size}: {exc}; install the train extra for it)", file=sys.stderr)
    lines = log_path.read_text(errors="replace").splitlines() if log_path.exists() else []
    if lines:
        print(f"(model export printed {len(lines)} lines, kept out of the table; first: {lines[0][:120]})",
              file=sys.stderr)
    return built


def _dense_ort(shape, n_modes: int, path: Path, rng) -> Path:
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    n_in = int(np.prod(shape))
    w = numpy_helper.from_array(rng.standard_normal((n_in, n_modes)).astype(np.float32), "R_T")
    g = helper.make_graph(
        [helper.make_node("Reshape", ["wfs", "flat_shape"], ["flat"]), helper.make_node("MatMul", ["flat", "R_T"], ["m"]),
         helper.make_node("Reshape", ["m", "out_shape"], ["modes"])], "dense_mvm",
        [helper.make_tensor_value_info("wfs", TensorProto.FLOAT, [1, *shape])],
        [helper.make_tensor_value_info("modes", TensorProto.FLOAT, [1, n_modes])],
        [w, numpy_helper.from_array(np.array([1, n_in], np.int64), "flat_shape"),
         numpy_helper.from_array(np.array([1, n_modes], np.int64), "out_shape")])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.save(m, str(path))
    return path


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rtc bench engine", description=__doc__.split("\n\n")[0])
    p.add_argument("--json", type=Path, help="write the results as a JSON list of cases")
    p.add_argument("--model", action="append", default=[], metavar="PATH[@PRECISION]",
                   help="also time this model file / export dir (repeatable); @fp32, @fp16 or @int8 loads it at that "
                        "precision, else 'auto' (on the CPU: the loader's pick of X_fp32.onnx / X_int8.onnx)")
    p.add_argument("--sizes", default="small,magaox",
                   help="comma list of: " + ", ".join(SIZES) + " ('': only the --model files)")
    p.add_argument("--iters", type=int, default=1000, help="timed calls per case (default 1000)")
    p.add_argument("--threads", type=int, default=None, help="ORT intra-op threads (default min(2, CPUs))")
    p.add_argument("--no-spin", action="store_true", help="disable ORT thread spinning")
    p.add_argument("--providers", default="auto", help="comma list of cpu,cuda,tensorrt or 'auto' (all available)")
    p.add_argument("--seed", type=int, default=0)
    return p


def main(argv: list[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    import onnxruntime as ort

    from engines.engine import load_engine
    from engines.errors import EngineError
    from engines.linear_engine import save_linear
    from engines.metadata import ModelMetadata
    from engines.onnx_engine import resolve_provider

    sizes = [s.strip() for s in args.sizes.split(",") if s.strip()]
    bad = [s for s in sizes if s not in SIZES]
    if bad:
        print(f"rtc bench engine: unknown size {bad[0]!r} (choose from {', '.join(SIZES)})", file=sys.stderr)
        return 2
    try:
        providers = ([p for p in ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")
                      if p in ort.get_available_providers()] if args.providers == "auto"
                     else [resolve_provider(p.strip()) for p in args.providers.split(",")])
    except EngineError as exc:
        print(f"rtc bench engine: {exc}", file=sys.stderr)
        return 2
    opts = {"threads": args.threads, "spin": not args.no_spin}
    rng = np.random.default_rng(args.seed)
    results: list[dict] = []
    machine = describe("onnxruntime", "torch")
    header = header_lines(machine) + [f"settings: iters {args.iters}, ORT threads {args.threads or min(2, os.cpu_count() or 1)}, "
                           f"spin {not args.no_spin}, built cases sequential, --model files interleaved (blocks of 100), graph opt ALL, numpy threads "
                           f"{os.environ.get('OPENBLAS_NUM_THREADS', 'default')}"]

    def record(case, size, provider, precision, stats, **extra):
        row = {"case": case, "size": size, "provider": provider, "precision_executed": precision, **stats, **extra}
        results.append(row)
        print(f"{case:<22} {size:<7} {provider:<26} {precision:<44} {row['median_us']:>9.1f} {row['p99_us']:>9.1f} "
              f"{row['max_us']:>9.1f}", flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        built = _build_models(sizes, tmp, args.seed)  # before the table: exporter messages go to a log
        sys.stderr.flush()
        for line in header:
            print(line)
        print(f"{'case':<22} {'size':<7} {'provider':<26} {'precision_executed':<44} {'median_us':>9} "
              f"{'p99_us':>9} {'max_us':>9}", flush=True)
        for size in sizes:
            shape, n_modes, cfg = SIZES[size]
            x = rng.standard_normal(shape).astype(np.float32)
            out = np.empty(n_modes, np.float32)
            dense = rng.standard_normal((n_modes, x.size)).astype(np.float32)
            record("dense-mvm-numpy", size, "numpy", "fp32",
                   time_engine(lambda a, o: np.dot(dense, a.reshape(-1), out=o), x, out, args.iters),
                   weights=int(dense.size))
            meta = ModelMetadata(shape, n_modes, f"bench-{size}", "none", "bench", "fp32", "linear")
            mask = input_valid_mask(shape)
            lin = load_engine(save_linear(tmp / f"lin_{size}.npz", rng.standard_normal(
                (n_modes, int(mask.sum()))).astype(np.float32), meta, mask))
            record("linear-engine", size, lin.provider, lin.precision_executed,
                   time_engine(lin.run, x, out, args.iters), weights=int(lin.control_matrix.size))
            try:
                dense_path = _dense_ort(shape, n_modes, tmp / f"dense_{size}.onnx", rng)
            except ImportError as exc:  # the onnx package (train extra) builds the graph; the runtime does not
                print(f"(no dense-mvm-ort at {size}: {exc})", file=sys.stderr)
                providers_dense = []
            else:
                providers_dense = providers
            for prov in providers_dense:
                sess = ort.InferenceSession(str(dense_path), _dense_opts(args),
                                            providers=list(dict.fromkeys([prov, "CPUExecutionProvider"])))
                feed = {"wfs": x[None]}
                record("dense-mvm-ort", size, sess.get_providers()[0], "fp32",
                       time_engine(lambda a, o, s=sess, f=feed: s.run(None, f), x, out, args.iters))
            if size not in built:
                continue
            rep = built[size]
            for prov in providers:
                for prec in ("fp32", "fp16", "int8"):
                    if prec == "int8" and prov != "CPUExecutionProvider":
                        continue
                    eng = load_engine(rep["files"][prec], provider=prov, precision=prec, **opts)  # this file
                    record(f"cnn-{prec}-file", size, eng.provider, eng.precision_executed,
                           time_engine(eng.run, x, out, args.iters),
                           error_vs_fp32=rep["errors"].get({"fp16": "fp16_weights_vs_fp32",
                                                            "int8": "int8_vs_fp32"}.get(prec, ""), 0.0),
                           config=cfg)
        cases = []  # the --model files: timed together, interleaved, on one of their own real frames
        for spec in args.model:
            path, _, prec = spec.partition("@")
            prec = prec or "auto"
            for prov in providers:
                try:
                    eng = load_engine(path, provider=prov, precision=prec, **opts)
                except EngineError as exc:
                    print(f"rtc bench engine: {path} ({prec}): {exc}", file=sys.stderr)
                    return 1
                ref = eng.metadata.reference
                x = (np.ascontiguousarray(ref.x[-1], np.float32) if ref is not None
                     else rng.standard_normal(eng.input_shape).astype(np.float32))
                chosen = getattr(eng, "selection", None)  # precision "auto": the loader's pick on this CPU
                label = f"model:{Path(path).name}" + (f"->{Path(eng.path).name}" if chosen else
                                                      f"@{prec}" if prec != "auto" else "")
                cases.append((label, eng, x, {"selection": chosen} if chosen else {}))
        stats = time_interleaved([(e.run, x, np.empty(e.n_modes, np.float32)) for _, e, x, _ in cases], args.iters)
        for (label, eng, _, extra), st in zip(cases, stats):
            record(label, f"{eng.input_shape[1]}px", eng.provider, eng.precision_executed, st,
                   model=str(eng.path), interleaved=len(cases) > 1, **extra)
    if args.json:
        args.json.write_text(json.dumps([r | {"machine": machine} for r in results], indent=1))
        print(f"wrote {len(results)} cases to {args.json}")
    return 0


def _dense_opts(args):
    from engines.onnx_engine import session_options

    return session_options(args.threads, not args.no_spin)


if __name__ == "__main__":
    sys.exit(main())
