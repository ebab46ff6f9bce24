"""upwfs-rtc's application layer: the control daemon and everything around it, one subpackage per role.

- :mod:`rtc.daemon` - the process of ``rtc run``: one AO loop from WFS frames to DM commands, controlled over
  ZeroMQ (the loop and its frame kernel, the control plane, the process around them);
- :mod:`rtc.record` - telemetry recording and hardware-in-the-loop replay (``rtc record``, ``rtc replay``);
- :mod:`rtc.offline` - work away from the loop: training data, calibration, training, evaluation;
- :mod:`rtc.demo` - the closed-loop comparison on the simulated bench (``rtc demo``);
- :mod:`rtc.bench` - every benchmark (``rtc bench NAME``) and the machine description they print;
- :mod:`rtc.view` - the live stream viewer (``rtc view``);
- :mod:`rtc.docgen` - documents generated from the software itself (the config reference);
- :mod:`rtc.cli` - the ``rtc`` command line: one thin module per subcommand, parsing and calling the above;
- :mod:`rtc.client` - the Python client of a running daemon (:class:`~rtc.client.LoopClient`: every control
  command, telemetry subscription), what ``rtc ctl`` and scripts use;
- :mod:`rtc.errors` (the base :class:`~rtc.errors.RtcError` and the daemon's errors), :mod:`rtc.paths` (where
  the shipped configs and models are), :mod:`rtc.procs` (child processes of the ``rtc`` command line).

The daemon and the recorder never import the simulator, torch or matplotlib (``tests/test_import_graph.py``).
"""
