"""Throttled log lines, decided before rclpy's logger is called."""

import time


class LogThrottle:
    """At most one line per key and period, decided by a dictionary lookup.

    rclpy's own ``throttle_duration_sec`` identifies its caller on every call, even one it then
    suppresses (``inspect.getframeinfo`` reads the caller's source): about 0.5 ms a call, which
    a flood of bad wrenches at 1 kHz, or a fault estimate that changes every cycle, would pay
    per message. So the node asks here first and calls its logger only for a line that goes
    out.
    """

    def __init__(self, period, clock=time.monotonic):
        """Allow one line per key every ``period`` seconds of ``clock``."""
        self.period = float(period)
        self._clock = clock
        self._last = {}

    def due(self, key, period=None):
        """Return True if a line for ``key`` may go out now (and count it as out)."""
        now = self._clock()
        last = self._last.get(key)
        if last is not None and now - last < (self.period if period is None else period):
            return False
        self._last[key] = now
        return True
