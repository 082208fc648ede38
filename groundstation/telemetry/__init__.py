"""Telemetry: log-block planning (logplan), MCAP recording (recorder), topic schemas (topics),
and wiring cflib log callbacks to the recorder (attach)."""

from groundstation.telemetry.logplan import LogPlan, LogPlanError, flight_needs, plan_logging
from groundstation.telemetry.recorder import FlightRecorder

__all__ = ["FlightRecorder", "LogPlan", "LogPlanError", "flight_needs", "plan_logging"]
