"""``rtc demo``: close the loop on the simulated bench with each engine/sensor pair, as separate processes.

- :mod:`~rtc.demo.run` one case (``rtc sim`` + ``rtc run`` [+ ``rtc record``] in a private stream directory);
- :mod:`~rtc.demo.report` the table and the figures; :mod:`~rtc.demo.hil` replay a recorded case through a
  fresh daemon and compare outputs; :mod:`~rtc.demo.procs` starting and stopping processes.
"""
