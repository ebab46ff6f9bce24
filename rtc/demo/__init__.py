"""``rtc demo``: close the loop on the simulated bench with three systems, as separate processes.

- :mod:`~rtc.demo.cases` the systems and each case's loop config (the shipped TOML plus the demo's overrides);
- :mod:`~rtc.demo.run` one case (``rtc sim`` + ``rtc run`` [+ ``rtc record``] in a private stream directory)
  and the open-loop reference; :mod:`~rtc.demo.report` the table and ``summary.json``;
  :mod:`~rtc.demo.figures` the PSF and Strehl PNGs; :mod:`~rtc.demo.hil` replay a recorded case through a
  fresh daemon and compare outputs (processes started and stopped by :mod:`rtc.procs`).
"""
