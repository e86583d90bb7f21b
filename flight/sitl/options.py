"""Options of the built-in SITL vehicle (validated once, at the edge) and its UDP ports.

Ports follow PX4 SITL (``ROMFS/px4fmu_common/init.d-posix/px4-rc.mavlink``) for instance N:

- API / offboard link: the vehicle listens on 127.0.0.1:(14580 + N) and sends to
  127.0.0.1:(14540 + N), where MAVSDK (``udpin://0.0.0.0:14540``) and pymavlink
  (``udpin:0.0.0.0:14540``) listen;
- ground-station link: the vehicle listens on 127.0.0.1:(18570 + N) and sends to
  127.0.0.1:14550 (the same port for every instance, as PX4).

Either link also answers any loopback address that sends it MAVLink (the latest few), so a
second client may talk to the listening port directly. Nothing is bound or sent beyond
127.0.0.1. As with PX4, instances 40 apart share a port (14540 + 40 = 14580): pick instances
whose port sets do not meet when running several vehicles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import pydantic

#: PX4 SITL's default home (Zurich), as the shared defaults fix it.
DEFAULT_HOME = (47.397742, 8.545594, 488.0)
LOOPBACK = "127.0.0.1"


class _Options(pydantic.BaseModel):
    # flight/ imports nothing of perception/ (the house plan), so not perception.config.Options:
    # the same rules, unknown fields are errors and values immutable.
    model_config = pydantic.ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class SitlOptions(_Options):
    """How the built-in vehicle runs (``pathfinder sitl`` flags or a TOML/YAML file)."""

    speed: float = pydantic.Field(1.0, gt=0.0, le=1000.0,
                                  description="simulated seconds per wall-clock second")
    home: tuple[float, float, float] = pydantic.Field(
        DEFAULT_HOME, description="home latitude (deg), longitude (deg), altitude (m AMSL)")
    instance: int = pydantic.Field(0, ge=0, le=999, description="PX4 instance: port offset")
    system_id: int = pydantic.Field(1, ge=1, le=250, description="MAVLink system ID")
    physics_rate_hz: int = pydantic.Field(400, ge=200, le=2000,
                                          description="physics and inner-loop rate (Hz)")
    imu_noise: bool = pydantic.Field(True, description="add sensor noise to HIGHRES_IMU")
    seed: int = pydantic.Field(0, ge=0, description="seed of the sensor noise")
    signing_key: Path | None = pydantic.Field(
        None, description="MAVLink 2 signing key file (0600); None: no signing")
    gcs_link: bool = pydantic.Field(True, description="serve the ground-station link too")
    params: dict[str, float] = pydantic.Field(
        default_factory=dict, description="parameter values at boot (PX4 names)")

    @pydantic.field_validator("home")
    @classmethod
    def _check_home(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        lat, lon, alt = v
        if not all(math.isfinite(x) for x in v):
            raise ValueError("home must be finite")
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            raise ValueError(f"home latitude/longitude out of range: {lat}, {lon}")
        if not -500.0 <= alt <= 9000.0:
            raise ValueError(f"home altitude {alt} m AMSL out of range")
        return v

    @pydantic.field_validator("physics_rate_hz")
    @classmethod
    def _check_rate(cls, v: int) -> int:
        if v % 200:
            raise ValueError("physics_rate_hz must be a multiple of 200 (HIGHRES_IMU is 200 Hz)")
        return v

    @pydantic.field_validator("params")
    @classmethod
    def _check_params(cls, v: dict[str, float]) -> dict[str, float]:
        from flight.sitl.params import ParamError, ParamStore

        try:
            ParamStore(v)
        except ParamError as err:
            raise ValueError(str(err)) from None
        return v

    @property
    def ports(self) -> SitlPorts:
        """The UDP ports of this instance."""
        return SitlPorts.for_instance(self.instance)


@dataclass(frozen=True)
class SitlPorts:
    """Local (vehicle) and remote (client) UDP ports of one instance."""

    api_local: int
    api_remote: int
    gcs_local: int
    gcs_remote: int

    @classmethod
    def for_instance(cls, instance: int) -> SitlPorts:
        """PX4 SITL's ports for instance ``instance``."""
        return cls(api_local=14580 + instance, api_remote=14540 + instance,
                   gcs_local=18570 + instance, gcs_remote=14550)

    @property
    def api_url(self) -> str:
        """What a MAVSDK client of the API link connects with."""
        return f"udpin://{LOOPBACK}:{self.api_remote}"


def parse_home(text: str) -> tuple[float, float, float]:
    """``"LAT,LON,ALT"`` to a tuple (ValueError with a clear message)."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 3:
        raise ValueError(f"--home must be LAT,LON,ALT, got {text!r}")
    try:
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise ValueError(f"--home must be three numbers LAT,LON,ALT, got {text!r}") from None
    return lat, lon, alt
