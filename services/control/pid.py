"""One PID axis: P on the error, D on the **estimated** rate error, I with anti-windup, output clamp.

Role: pure arithmetic used by the hold law (controller.py), one instance per world axis x, y, z and yaw; called only
from the control thread. Follows the paper's formula out = P·e + I·∫e + D·de/dt, except that de/dt is taken from the
filter's velocity (reference velocity − estimated velocity), as tum_ardrone does: a differenced error would amplify
the position noise by the control rate and kick on every target change.

Anti-windup (only when ki > 0): the integral term is bounded by `i_limit` and the integrator stops while the output
is saturated in the direction the error would push it further (conditional integration / clamping).
"""

from __future__ import annotations

import math

from services.control.config import PidGains


def clamp(value: float, low: float, high: float) -> float:
    """`value` limited to [low, high]; a non-finite value becomes 0 (never a NaN command)."""
    if not math.isfinite(value):
        return 0.0
    return min(high, max(low, value))


class Pid:
    """A PID axis. `integral` [error·s] is its only state."""

    __slots__ = ("gains", "integral", "last_output", "saturated")

    def __init__(self, gains: PidGains) -> None:
        self.gains = gains
        self.integral = 0.0
        self.last_output = 0.0
        self.saturated = False

    def reset(self) -> None:
        """Forget the integral (after a state reset, a mode change or a hover)."""
        self.integral = 0.0
        self.last_output = 0.0
        self.saturated = False

    def update(self, error: float, rate_error: float, dt: float, feedforward: float = 0.0) -> float:
        """The clamped output for `error` (reference − estimate), `rate_error` (reference rate − estimated rate,
        e.g. v_ref − v) and the time `dt` [s] since the last update; `feedforward` [u] is added before the clamp."""
        g = self.gains
        if not (math.isfinite(error) and math.isfinite(rate_error)):
            self.saturated = True
            self.last_output = 0.0
            return 0.0
        base = g.kp * error + g.kd * rate_error + feedforward
        if g.ki > 0.0 and dt > 0.0 and math.isfinite(dt):
            bound = g.i_limit / g.ki
            candidate = clamp(self.integral + error * dt, -bound, bound)
            trial = base + g.ki * candidate
            winding_up = (trial > g.out_max and error > 0.0) or (trial < g.out_min and error < 0.0)
            if not winding_up:
                self.integral = candidate
        raw = base + g.ki * self.integral
        out = clamp(raw, g.out_min, g.out_max)
        self.saturated = out != raw
        self.last_output = out
        return out
