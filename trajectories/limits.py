"""Flight limits of a mission (DESIGN.md §3 ``[limits]``), checked hard."""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class Limits:
    """Hard limits a plan must respect."""

    max_speed: float = 1.5  # m/s
    max_acceleration: float = 4.0  # m/s^2
    max_thrust: float = 0.50  # N, total
    max_body_rate: float = 10.0  # rad/s
    max_tilt_deg: float = 35.0  # deg
    min_separation: float = 0.3  # m, ellipsoid radius in xy; z uses 3x

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not value > 0:
                raise ValueError(f"limit {name} must be positive, got {value}")

    def to_json(self) -> dict:
        return asdict(self)
