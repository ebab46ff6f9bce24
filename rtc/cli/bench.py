"""``rtc bench NAME``: dispatch to the benchmark living beside the code it measures."""

from __future__ import annotations

import importlib
import sys

BENCHES: dict[str, tuple[str, str]] = {
    "streams": ("rtc.bench.streams", "post->wake latency of our ISIO streams vs a posix_ipc baseline"),
    "sim": ("rtc.bench.sim", "simulator frames/s (unmodulated, modulated, atmosphere, DM) vs hcipy"),
    "engine": ("rtc.bench.engine", "reconstructor latency per engine x precision x provider vs dense MVM"),
    "loop": ("rtc.bench.loop", "end-to-end WFS frame -> DM command latency of the daemon"),
    "control": ("rtc.bench.control", "DM post gaps at 2 kHz while a client sends each kind of control message"),
    "stalls": ("rtc.bench.stalls", "how often a spinning thread loses its CPU, how late a sleeper wakes"),
    "record": ("rtc.bench.record", "recorder throughput and drops at 4x64x64 float32, 2 kHz"),
    "faults": ("rtc.bench.faults", "seeded fault injection on a running loop: crashes, stuck loops, recorder losses"),
    "operator": ("rtc.bench.operator", "the operator's tools through the daemon against rtc sim: Strehl off / on"),
}


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        width = max(map(len, BENCHES))
        print("usage: rtc bench NAME [--json PATH] [options]\n\nbenchmarks:")
        for name, (_, text) in BENCHES.items():
            print(f"  {name:<{width}}  {text}")
        return 0 if argv else 2
    if argv[0] not in BENCHES:
        print(f"rtc bench: unknown benchmark {argv[0]!r} (choose from {', '.join(BENCHES)})", file=sys.stderr)
        return 2
    module = importlib.import_module(BENCHES[argv[0]][0])
    return int(module.main(argv[1:]) or 0)
