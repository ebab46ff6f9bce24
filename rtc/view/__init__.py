"""``rtc view``: a live window on the loop's streams (WFS frame, DM map, modal coefficients, latency histogram).

- :mod:`~rtc.view.panels` how each kind of stream is drawn (units, colour scales, axes);
- :mod:`~rtc.view.live` following the streams without slowing their writers, the window and ``--snapshot``.

Reads streams only (no daemon import); matplotlib (the ``plot`` extra) is imported when a view starts.
"""
