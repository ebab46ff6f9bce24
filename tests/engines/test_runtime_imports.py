"""The runtime path (``import engines``, loading and running an engine) never imports torch or onnx."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_import_engines_pulls_no_torch_onnx_or_onnxruntime():
    code = ("import sys, engines, engines.preprocess, engines.metadata, engines.linear_engine; "
            "bad = [m for m in ('torch', 'onnx', 'onnxruntime') if m in sys.modules]; print(bad); "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, timeout=60)


def test_onnx_engine_module_pulls_no_torch_or_onnx():
    code = ("import sys, engines.onnx_engine, engines.engine; "
            "bad = [m for m in ('torch', 'onnx') if m in sys.modules]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, timeout=60)


def test_training_data_module_pulls_no_torch():
    code = ("import sys, engines.training.data; assert 'torch' not in sys.modules; "
            "from engines.training import train; assert 'torch' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, timeout=60)
