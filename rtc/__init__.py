"""The control daemon: one process per AO loop, from WFS frames to DM commands, controlled over ZeroMQ.

Layout (the chain, in order):

- :mod:`rtc.config` - the loop's configuration tree (``rtc run CONFIG.toml``);
- :mod:`rtc.loop` - the hot loop :class:`RtcLoop` (preprocess -> engine -> filter -> DM, per frame);
- :mod:`rtc.controller` - CACAO-like modal filter; :mod:`rtc.dmcomb` - M2C and DM channel sum;
- :mod:`rtc.timing` - per-stage timing statistics; :mod:`rtc.safety` - interlocks;
- :mod:`rtc.params` - typed parameters; :mod:`rtc.commands` + :mod:`rtc.server` - control and telemetry;
- :mod:`rtc.swap` - checked engine swap; :mod:`rtc.rtsettings`, :mod:`rtc.sdnotify` - process settings;
- CLIs: :mod:`rtc.cli` (``rtc``), :mod:`rtc.daemon_cli` (``rtc run``), :mod:`rtc.ctl` (``rtc ctl``),
  :mod:`rtc.bench_loop` (``rtc bench loop``).

Names are imported lazily so that ``rtc --help`` stays light (no numpy, engines or ZeroMQ at import).
"""

from __future__ import annotations

import importlib

__all__ = [
    "ControlServer",
    "DaemonConfigError",
    "LoopConfig",
    "LoopStatistics",
    "ModalController",
    "ParamError",
    "ProtocolError",
    "RtcError",
    "RtcLoop",
    "SafetyMonitor",
    "StageStatistics",
    "SwapError",
    "load_loop_config",
    "mfilt_update",
]

_WHERE = {
    "ControlServer": "rtc.server",
    "DaemonConfigError": "rtc.errors",
    "LoopConfig": "rtc.config",
    "LoopStatistics": "rtc.timing",
    "ModalController": "rtc.controller",
    "ParamError": "rtc.errors",
    "ProtocolError": "rtc.errors",
    "RtcError": "rtc.errors",
    "RtcLoop": "rtc.loop",
    "SafetyMonitor": "rtc.safety",
    "StageStatistics": "rtc.timing",
    "SwapError": "rtc.errors",
    "load_loop_config": "rtc.config",
    "mfilt_update": "rtc.controller",
}


def __getattr__(name: str) -> object:
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'rtc' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
