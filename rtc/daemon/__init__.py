"""The control daemon (``rtc run``): one process per AO loop, WFS frame -> preprocess -> engine -> modal filter
-> DM, every frame timed, controlled and observed over ZeroMQ.

- :mod:`~rtc.daemon.config` the loop's TOML tree; :mod:`~rtc.daemon.loop` :class:`RtcLoop`, the frame step and
  its state; :mod:`~rtc.daemon.loop_api` what other threads may ask of it; :mod:`~rtc.daemon.waiter` how the
  loop waits for a frame (semaphore, spin, poll); :mod:`~rtc.daemon.loopstreams` its streams (re-created, lost);
  :mod:`~rtc.daemon.fastpath` the per-frame micro-optimisations, each beside its plain version;
- :mod:`~rtc.daemon.modelio` engine and preprocessor from the config; :mod:`~rtc.daemon.model_check` the one
  check of a model against the loop (startup, fallback, swap);
- :mod:`~rtc.daemon.controller` the CACAO-like modal filter; :mod:`~rtc.daemon.dmcomb` M2C and DM channel sum;
  :mod:`~rtc.daemon.safety` the interlocks; :mod:`~rtc.daemon.timing` per-stage statistics;
- :mod:`~rtc.daemon.params` typed parameters; :mod:`~rtc.daemon.commands` what each control message does;
  :mod:`~rtc.daemon.server` the REP/PUB thread; :mod:`~rtc.daemon.protocol` the msgpack wire format and client;
  :mod:`~rtc.daemon.swap` the checked engine swap;
- :mod:`~rtc.daemon.rtsettings` SCHED_FIFO, affinity, memory locking; :mod:`~rtc.daemon.sdnotify` systemd.

Imports streams, engines and conftree only: never the simulator, torch or matplotlib.
"""
