"""Work away from the loop: simulated training data, linear calibration, CNN training and evaluation.

- :mod:`~rtc.offline.screens` random power-law wavefronts in modal space; :mod:`~rtc.offline.sensing` the
  simulator's pyramid + the daemon's own preprocessing; :mod:`~rtc.offline.datagen` chunked, seeded, resumable
  data sets; :mod:`~rtc.offline.pairs` the same from recorded bench pairs;
- :mod:`~rtc.offline.calibrate` push-pull interaction matrix and truncated-SVD reconstructor (simulator backend),
  :mod:`~rtc.offline.calibrate_streams` the same through streams (a real bench or ``rtc sim``);
- :mod:`~rtc.offline.train_config`, :mod:`~rtc.offline.train`, :mod:`~rtc.offline.ship` the ``rtc train``
  pipeline; :mod:`~rtc.offline.evaluate` the dynamic-range evaluation;
- :mod:`~rtc.offline.progress` progress bars; :mod:`~rtc.offline.errors` errors.

May drive the simulator (sim_hw) directly; torch only inside functions (engines.training).
"""
