"""Event trigger of the secondary control (thesis Section 2.7.3, eq. (2.79)).

psi_i(t) = A^v |v_i(t) - v_i(tau)| + A^w |omega_i(t) - omega_i(tau)| + A^P |P_i(t) - P_i(tau)|
           + A^Q |Q_i(t) - Q_i(tau)|                                                    (2.79)

on per-unit |v_o|, omega, P, Q (our choice: the thesis does not state the units of psi), tau the
time of the last message sent; a message goes out when psi > 1. The first evaluation after
activation always sends, and an optional dwell time is the minimum time between two messages (0
means the evaluation period, i.e. at most one message per control period).
"""

from __future__ import annotations


def psi(gains: dict, now: tuple, sent: tuple) -> float:
    """(2.79): ``gains`` {v, w, p, q} = A^x_sec; ``now`` and ``sent`` are (v, omega, P, Q) in pu."""
    return sum(gains[k] * abs(x - x0) for k, x, x0 in zip("vwpq", now, sent))


class EventTrigger:
    """Holds the last sent values and time; ``fire`` decides and, if it fires, records."""

    def __init__(self, gains: dict, dwell_s: float = 0.0):
        self.gains = dict(gains)
        self.dwell_s = dwell_s
        self.last: tuple | None = None  # (v, omega, P, Q) of the last message [pu]
        self.t_last = float("-inf")

    def fire(self, t: float, v: float, omega: float, p: float, q: float) -> bool:
        now = (v, omega, p, q)
        if self.last is not None and (t - self.t_last < self.dwell_s - 1e-12 or psi(self.gains, now, self.last) <= 1.0):
            return False
        self.last, self.t_last = now, t
        return True
