"""Loss-of-state failsafe.

No good simulator state for `timeout_us` (the scenario's `firmware.failsafe_timeout_ms`, 200 ms
by default) on the firmware's own clock: the vehicle enters failsafe — wings level (φ_c = 0), hold
the altitude and airspeed of the last good state, integrators frozen because the state they would
integrate is stale — and says so on STATUSTEXT. The first good state afterwards ends it.
A non-finite state does not count as a good state.
"""
from __future__ import annotations


class Failsafe:
    __slots__ = ("timeout_us", "active", "entries", "exits", "last_good_us", "hold_z_m",
                 "hold_airspeed_m_s", "have_state")

    def __init__(self, timeout_us: int) -> None:
        self.timeout_us = int(timeout_us)
        self.active = False
        self.entries = 0
        self.exits = 0
        self.last_good_us = 0
        self.hold_z_m = 0.0
        self.hold_airspeed_m_s = 0.0
        self.have_state = False

    def good_state(self, now_us: int, z_m: float, airspeed_m_s: float) -> bool:
        """A good state arrived at `now_us`. Returns True when this ends a failsafe."""
        self.last_good_us = now_us
        self.hold_z_m = z_m
        self.hold_airspeed_m_s = airspeed_m_s
        self.have_state = True
        if self.active:
            self.active = False
            self.exits += 1
            return True
        return False

    def check(self, now_us: int) -> bool:
        """Call every tick. Returns True when failsafe has just been entered.
        Before the first state ever arrives there is nothing to hold: not a failsafe (the vehicle
        is still waiting for the simulator)."""
        if self.active or not self.have_state:
            return False
        if now_us - self.last_good_us > self.timeout_us:
            self.active = True
            self.entries += 1
            return True
        return False
