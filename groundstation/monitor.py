"""Live state of each drone from cflib log blocks, on the drone's own clock.

The flight code waits on *drone* time (DESIGN.md §5): a `DroneMonitor` keeps
the latest estimate, setpoint and battery of one drone together with its
unwrapped 24-bit millisecond log timestamp, so a simulator running faster
than real time works unchanged.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np
from cflib.crazyflie.log import LogConfig

STATE_VARIABLES = ("stateEstimate.x", "stateEstimate.y", "stateEstimate.z",
                   "ctrltarget.x", "ctrltarget.y", "ctrltarget.z")
HEALTH_VARIABLES = ("pm.vbat", "kalman.varX", "kalman.varY", "kalman.varZ")  # position variances
TIMESTAMP_WRAP = 1 << 24  # log timestamps are 24-bit milliseconds


class MonitorTimeout(TimeoutError):
    """A drone did not report in time; the message names it."""


@dataclass
class DroneMonitor:
    """Latest telemetry of one drone; thread-safe, fed by cflib callbacks."""

    name: str
    values: dict[str, float] = field(default_factory=dict)
    drone_time_ms: int = -1  # unwrapped; -1 before the first packet
    packets: int = 0
    listeners: list[Callable[[str, int, dict], None]] = field(default_factory=list)
    _last_raw: int = -1
    _wraps: int = 0
    _cond: threading.Condition = field(default_factory=threading.Condition)
    _configs: list[LogConfig] = field(default_factory=list)

    def on_data(self, timestamp: int, data: dict, _config=None) -> None:
        """cflib data callback: store values and advance the unwrapped drone clock."""
        with self._cond:
            if self._last_raw >= 0 and timestamp < self._last_raw - TIMESTAMP_WRAP // 2:
                self._wraps += 1
            self._last_raw = timestamp
            now = timestamp + self._wraps * TIMESTAMP_WRAP
            self.drone_time_ms = max(self.drone_time_ms, now)
            self.values.update(data)
            self.packets += 1
            self._cond.notify_all()
        for listener in self.listeners:
            listener(self.name, now, data)

    def position(self) -> np.ndarray:
        with self._cond:
            return np.array([self.values.get(f"stateEstimate.{a}", np.nan) for a in "xyz"])

    def setpoint(self) -> np.ndarray:
        with self._cond:
            return np.array([self.values.get(f"ctrltarget.{a}", np.nan) for a in "xyz"])

    def wait_for_time(self, target_ms: int, wall_timeout: float) -> None:
        """Block until the drone's clock reaches ``target_ms``; MonitorTimeout otherwise."""
        deadline = time.monotonic() + wall_timeout
        with self._cond:
            while self.drone_time_ms < target_ms:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise MonitorTimeout(
                        f"{self.name}: no telemetry up to drone time {target_ms} ms "
                        f"(last {self.drone_time_ms} ms) within {wall_timeout:.1f} s")
                self._cond.wait(min(left, 0.1))

    def wait_first(self, wall_timeout: float) -> None:
        self.wait_for_time(0, wall_timeout)

    def watch_link(self, cf) -> None:
        """Keep cflib's link quality (0..100 %) of ``cf`` as ``link.quality``."""
        def quality(value: float) -> None:
            with self._cond:
                self.values["link.quality"] = float(value)

        cf.link_statistics.link_quality_updated.add_callback(quality)

    def start(self, cf, period_ms: int = 20, health_period_ms: int = 100,
              available: Iterable[str] | None = None) -> None:
        """Create and start the log blocks on ``cf`` (a cflib Crazyflie)."""
        names = set(available) if available is not None else None
        for block, variables, period in (("cf-state", STATE_VARIABLES, period_ms),
                                         ("cf-health", HEALTH_VARIABLES, health_period_ms)):
            config = LogConfig(name=block, period_in_ms=period)
            for var in variables:
                if names is None or var in names:
                    config.add_variable(var, "float")
            if not config.variables:
                continue
            cf.log.add_config(config)
            config.data_received_cb.add_callback(self.on_data)
            config.start()
            self._configs.append(config)

    def stop(self) -> None:
        for config in self._configs:
            try:
                config.stop()
                config.delete()
            except Exception:  # link may already be gone
                pass
        self._configs.clear()


def log_toc_names(cf) -> set[str]:
    """All 'group.name' log variables in a connected drone's TOC."""
    toc = cf.log.toc.toc
    return {f"{group}.{name}" for group, items in toc.items() for name in items}
