"""Work away from the loop: simulated training data, linear calibration, CNN training and evaluation.

- :mod:`~rtc.offline.screens` random power-law wavefronts in modal space; :mod:`~rtc.offline.sensing` the
  simulator's pyramid + the daemon's own preprocessing; :mod:`~rtc.offline.datagen` chunked, seeded, resumable
  data sets; :mod:`~rtc.offline.pairs` the same from recorded bench pairs;
- :mod:`~rtc.offline.calibrate` push-pull interaction matrix and truncated-SVD reconstructor (simulator backend),
  :mod:`~rtc.offline.calibrate_streams` the same through streams (a real bench or ``rtc sim``);
- :mod:`~rtc.offline.train_config`, :mod:`~rtc.offline.train`, :mod:`~rtc.offline.ship` the ``rtc train``
  pipeline;
- ``rtc eval``: :mod:`~rtc.offline.evaluate` the open-loop dynamic range; :mod:`~rtc.offline.loopsim` one AO loop
  in simulated time, in this process (the core of the closed-loop evaluations); :mod:`~rtc.offline.closed_loop`
  Strehl sweeps over magnitude, seeing and seed (:mod:`~rtc.offline.regularised` the MMSE-style linear
  reconstructor they may give the linear systems); :mod:`~rtc.offline.budget` the error budget and transfer
  functions; :mod:`~rtc.offline.robustness` misregistration and NCPA, with :mod:`~rtc.offline.optical_gain`
  (optical gains by push-pull at the working point) and :mod:`~rtc.offline.og_tracking` (the same by modal
  dithering during the run); :mod:`~rtc.offline.geometry` the detector geometry's cost in noise;
  :mod:`~rtc.offline.runs` resumable, parallel sweeps;
- behind ``rtc eval``'s command line: :mod:`~rtc.offline.eval_open_loop` (dynamic range, noise, geometry) and
  :mod:`~rtc.offline.eval_sweeps` (closed loop, robustness) check their arguments, run and hand back an
  :mod:`~rtc.offline.eval_report` (text, JSON, figures); :mod:`~rtc.offline.eval_cases` the reconstructors the
  open-loop evaluations compare;
- :mod:`~rtc.offline.progress` progress bars; :mod:`~rtc.offline.errors` errors.

May drive the simulator (sim_hw) directly; torch only inside functions (engines.training).
"""
