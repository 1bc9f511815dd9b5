"""The vehicle's own ``cic.VehicleStatus``, built from its latest LAN inputs (pure; time is an argument)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from odvd import typed
from odvd.messages import MessageSet
from odvd.types.cic import VehicleStatus
from services.common.geometry import Intersection, Path
from services.common.odometry import OdometryCheck

__all__ = ["AUTOMATION", "VEHICLE_TYPES", "InputFreshness", "StatusBuilder", "VehicleIdentity"]

VEHICLE_TYPES = {"car": 1, "truck": 2, "bus": 3, "emergency": 4}
AUTOMATION = {"autonomous": 1, "human": 2}


@dataclass(frozen=True, slots=True)
class VehicleIdentity:
    whoami: str
    vehicle_type: int  # 1 car, 2 truck, 3 bus, 4 emergency
    automation: int  # 1 autonomous, 2 human
    length: float  # m


@dataclass(frozen=True, slots=True)
class InputFreshness:
    position_age: float  # s since the last position input (inf if none yet)
    speed_age: float
    stale: bool
    fault: str | None = None  # why fresh inputs are not believed (the GNSS track against the wheel speed)


class StatusBuilder:
    """The vehicle's own ``cic.VehicleStatus`` from its latest LAN inputs.

    Inputs carry the monotonic time they were received (``now``), which decides their freshness: a status
    whose position or speed input is older than ``input_max_age`` seconds has ``inputsStale`` set, and so
    does one whose GNSS track disagrees with the speed (:class:`services.common.odometry.OdometryCheck`: a
    proxy that publishes without a fix sends a position that is fresh but stands still or jumps).

    Every kinematic field is valid at the status' sampleTimestamp, the sample time of the latest position
    (the GNSS fix time): the path position is that fix projected on the path the vehicle drives --
    ``path_name``, else the path of the controller's ``ControllerState`` while that is fresh, else the path
    nearest to the vehicle (preferring the one whose heading matches and keeping the current choice unless
    another is clearly nearer).  The controller's own path position is not used: it is an estimate predicted
    to the controller's step time, and a receiver predicting from sampleTimestamp would predict it twice.
    """

    #: A path is "as near" as the nearest one if its lateral distance is within this (m).
    PATH_TIE_M = 2.0

    def __init__(
        self,
        ms: MessageSet,
        intersection: Intersection,
        identity: VehicleIdentity,
        *,
        path_name: str | None = None,
        input_max_age: float = 0.5,
    ) -> None:
        self.ms = ms
        self.intersection = intersection
        self.identity = identity
        if path_name is not None:
            intersection.path(path_name)  # IntersectionError if there is no such path
        self.fixed_path = path_name
        self.path_name: str | None = path_name
        self.input_max_age = input_max_age
        self._cls = typed.cls_of(ms, VehicleStatus)
        self.position: tuple[float, float] | None = None
        self.position_sample_us = 0
        self.position_at = -math.inf
        self.heading = 0.0
        self.heading_at = -math.inf
        self.speed = 0.0
        self.speed_at = -math.inf
        self.acceleration = 0.0
        self.acceleration_at = -math.inf
        self.controller_mode = 0
        self.controller_path: str | None = None  # the path the controller drives (ControllerState.path)
        self.controller_at = -math.inf
        self._enu: tuple[float, float] = (math.inf, math.inf)  # ENU of the last position
        self.odometry = OdometryCheck()

    # inputs -------------------------------------------------------------------------------------
    def on_position(self, lat: float, lon: float, sample_us: int, now: float) -> None:
        if not (math.isfinite(lat) and math.isfinite(lon) and -90 <= lat <= 90 and -180 <= lon <= 180):
            raise ValueError(f"position out of range: {lat}, {lon}")
        self.position = (lat, lon)
        self.position_sample_us = sample_us
        self.position_at = now
        self._enu = self.intersection.to_enu(lat, lon)
        self.odometry.on_fix(now, *self._enu)

    def on_heading(self, north_heading: float, now: float) -> None:
        if not math.isfinite(north_heading):
            raise ValueError(f"heading not finite: {north_heading}")
        self.heading = north_heading
        self.heading_at = now

    def on_speed(self, speed: float, now: float, *, wheels: bool = True) -> None:
        """The vehicle's speed; ``wheels``: from the wheels (CAN), not from the GNSS proxy, and so a check of
        the GNSS track (the odometry check takes only these)."""
        if not math.isfinite(speed):
            raise ValueError(f"speed not finite: {speed}")
        self.speed = speed
        self.speed_at = now
        if wheels:
            self.odometry.on_speed(now, speed)

    def on_acceleration(self, acceleration: float, now: float) -> None:
        if not math.isfinite(acceleration):
            raise ValueError(f"acceleration not finite: {acceleration}")
        self.acceleration = acceleration
        self.acceleration_at = now

    def on_controller(self, mode: int, now: float, path: str = "") -> None:
        """The controller's ``cic.ControllerState``: its mode, and the path it drives (empty: not chosen yet)."""
        if path and path not in self.intersection.paths:
            raise ValueError(f"the controller's path {path!r} is not in {self.intersection.name}")
        self.controller_mode = mode
        self.controller_path = path or None
        self.controller_at = now

    # geometry -----------------------------------------------------------------------------------
    def _geometry(self, now: float) -> tuple[float, float]:
        """(proximity, path position) of the last position, on the path the vehicle drives: the configured
        one, else the controller's while its state is fresh, else the nearest."""
        e, n = self._enu
        if self.fixed_path is not None:
            self.path_name = self.fixed_path
        elif self.controller_path is not None and now - self.controller_at <= self.input_max_age:
            self.path_name = self.controller_path
        else:
            self.path_name = self._nearest_path(e, n)
        return math.hypot(e, n), float(self.intersection.path(self.path_name).project(e, n))

    def _nearest_path(self, e: float, n: float) -> str:
        scored: list[tuple[float, float, str]] = []  # (lateral distance, heading error, name)
        heading_known = math.isfinite(self.heading_at)
        for name, path in self.intersection.paths.items():
            p = path.project(e, n)
            pe, pn = path.position_at(p)
            lateral = math.hypot(e - pe, n - pn)
            herr = _angle_diff(path.heading_at(p), self.heading) if heading_known else 0.0
            scored.append((lateral, herr, name))
        best_lateral = min(s[0] for s in scored)
        near = [s for s in scored if s[0] <= best_lateral + self.PATH_TIE_M]
        current = next((s for s in near if s[2] == self.path_name), None)
        if current is not None and current[1] <= math.pi / 2:
            return current[2]
        return min(near, key=lambda s: (s[1], s[0]))[2]

    def path(self) -> Path | None:
        return None if self.path_name is None else self.intersection.path(self.path_name)

    # output -------------------------------------------------------------------------------------
    def freshness(self, now: float) -> InputFreshness:
        pa, sa = now - self.position_at, now - self.speed_at
        fault = self.odometry.fault()
        old = not (pa <= self.input_max_age and sa <= self.input_max_age)
        return InputFreshness(pa, sa, old or fault is not None, fault)

    @property
    def has_position(self) -> bool:
        return self.position is not None

    def build(
        self, now: float, timestamp_us: int, *, latency_ms: float, connection_status: int
    ) -> VehicleStatus | None:
        """The status now (localSequence 0: the sender stamps each link's own), or None without a position."""
        if self.position is None:
            return None
        ident = self.identity
        lat, lon = self.position
        # Every kinematic field is valid at sampleTimestamp, the fix time: the path position is that fix's,
        # never the controller's estimate (already predicted to its own step time, a receiver that predicts
        # from sampleTimestamp would predict it twice).
        proximity, path_position = self._geometry(now)
        mode = self.controller_mode if now - self.controller_at <= self.input_max_age else 0
        fresh = self.freshness(now)
        return self._cls(
            whoami=ident.whoami,
            vehicleType=ident.vehicle_type,
            automation=ident.automation,
            latitude=lat,
            longitude=lon,
            heading=self.heading,
            speedLongitudinal=self.speed,
            speedLateral=0.0,
            acceleration=self.acceleration if now - self.acceleration_at <= self.input_max_age else 0.0,
            proximity=proximity,
            pathPosition=path_position,
            length=ident.length,
            connectionStatus=connection_status,
            latency=latency_ms,
            localTimestamp=timestamp_us,
            localSequence=0,
            inputsStale=fresh.stale,
            controlMode=mode if 0 <= mode <= 255 else 0,
            sampleTimestamp=self.position_sample_us,
        )


def _angle_diff(a: float, b: float) -> float:
    d = (a - b + math.pi) % (2 * math.pi) - math.pi
    return abs(d)
