"""Moving to a clear landing spot before the descent (a part of
:class:`~flightstack.onboard.state_machine.MissionStateMachine`): where the column below the vehicle is blocked, the
``landing_spot`` function (the loop passes :func:`flightstack.onboard.landing.find_landing_spot`) gives a clear
spot; the vehicle moves there at its altitude, then lands."""

from __future__ import annotations

import math
from collections.abc import Callable

from flightstack.onboard.config import OnboardConfig
from flightstack.onboard.decision import Decision, Observation
from flightstack.onboard.landing import LandingSpot
from flightstack.types import TrajectorySetpoint


class LandingSpotSteps:
    """The landing-spot steps of the mission state machine; a mixin: the state (``cfg``, ``entered_s``, the landing
    fields) and the helpers it calls (``_elapsed``, ``_stream_hold``) are the state machine's."""

    cfg: OnboardConfig
    entered_s: float | None
    _landing_spot: Callable[[tuple[float, float, float]], LandingSpot] | None
    _relocate_sp: TrajectorySetpoint | None
    _hold_sp: TrajectorySetpoint | None

    def _elapsed(self, obs: Observation) -> float:
        raise NotImplementedError  # the state machine's

    def _stream_hold(self, d: Decision) -> None:
        raise NotImplementedError  # the state machine's

    def _find_landing_spot(self, d: Decision, obs: Observation) -> None:
        """Land where the vehicle is, or first move to a spot whose descent column is clear."""
        if not (self._landing_spot is not None and self.cfg.mission.land_check_clear and obs.in_air
                and obs.pos_enu_m is not None):
            return
        try:
            spot = self._landing_spot(tuple(obs.pos_enu_m))
        except (ValueError, RuntimeError, FloatingPointError) as exc:  # never stop the landing on a check error
            d.events.append(f"landing-spot check failed ({type(exc).__name__}: {exc}): landing here")
            return
        if spot.relocated:
            self._relocate_sp = TrajectorySetpoint.hold(spot.pos_enu_m, obs.yaw_rad)
            self._hold_sp = self._relocate_sp
            d.events.append(f"landing: {spot.message}; moving there first")
        elif not spot.clear:
            d.events.append(f"landing: {spot.message}; landing here")

    def _relocating(self, d: Decision, obs: Observation) -> bool:
        """Moving to the landing spot: True while not there (hold setpoint = the spot), until the timeout."""
        if self._relocate_sp is None or not (obs.link_ok and obs.in_air):
            return False
        mc = self.cfg.mission
        dist = math.inf if obs.pos_enu_m is None else math.dist(obs.pos_enu_m, self._relocate_sp.pos_enu_m)
        settled = dist <= mc.land_relocate_tolerance_m and (obs.speed_mps is None or obs.speed_mps < 0.3)
        if not settled and self._elapsed(obs) < mc.land_relocate_timeout_s:
            self._stream_hold(d)
            return True
        if settled:
            d.events.append("landing: at the clear landing spot")
        else:
            d.events.append(f"landing: clear spot not reached in {mc.land_relocate_timeout_s:g} s "
                            f"({dist:.2f} m away): landing where the vehicle is")
        self._relocate_sp = None
        self.entered_s = obs.now_s  # then the usual land_hold_s hold, at the spot
        self._stream_hold(d)
        return True
