"""Where the shipped files are: loop and training configs (``rtc/configs``) and models (``engines/models``).

One home for these paths, so that moving a module never changes what ``rtc demo``, ``rtc eval`` or
``rtc bench loop`` load.
"""

from __future__ import annotations

from pathlib import Path

import engines

RTC_DIR = Path(__file__).resolve().parent
CONFIGS_DIR = RTC_DIR / "configs"
"""Shipped loop configs (``small_cnn.toml``, ...) and training configs (``train_small.toml``, ...)."""
MODELS_DIR = Path(engines.__file__).resolve().parent / "models"
"""Shipped models: ``<sim>_cnn_fp32.onnx``, ``<sim>_linear_*.npz``, ``<sim>_m2c.npz`` (from ``rtc sim m2c``),
``<sim>_models.json``."""
SOURCE_ROOT = RTC_DIR.parent
"""The source tree (working directory of the processes the demo starts)."""
