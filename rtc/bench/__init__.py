"""Every benchmark of ``rtc bench NAME``: each prints a table and, with ``--json PATH``, writes one object per case.

- :mod:`~rtc.bench.streams` post -> wake of our streams vs a posix_ipc baseline;
  :mod:`~rtc.bench.sim` simulator frames vs hcipy; :mod:`~rtc.bench.engine` reconstructor latency vs dense MVM;
  :mod:`~rtc.bench.loop` the daemon end to end, :mod:`~rtc.bench.loop_case` one of its cases (a shipped config,
  a camera process at a fixed cadence, every frame accounted); :mod:`~rtc.bench.stalls` the machine's own stalls;
  :mod:`~rtc.bench.record` recorder throughput; :mod:`~rtc.bench.control` DM post gaps while control messages
  arrive; :mod:`~rtc.bench.faults` seeded fault injection on a running loop (crashes, stuck loops, losses);
  :mod:`~rtc.bench.operator` the operator's tools through the daemon against ``rtc sim`` (Strehl off and on,
  shadow latency, hand-over steps), :mod:`~rtc.bench.operator_case` one of its runs;
- ``rtc bench loop --peer pyrtc``: :mod:`~rtc.bench.peer` our daemon and pyRTC side by side,
  :mod:`~rtc.bench.peer_pyrtc` pyRTC's side, :mod:`~rtc.bench.peer_args` the options they share with
  :mod:`~rtc.bench.loop`;
- :mod:`~rtc.bench.machine` the machine/versions block every benchmark prints and stores;
  :mod:`~rtc.bench.synthetic` a loop kit of the right shapes without a trained model.
"""
