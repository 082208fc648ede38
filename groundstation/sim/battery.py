"""Battery of the simulated Crazyflies: a 250 mAh LiPo that sags under thrust.

Terminal voltage V = V_oc(soc) - R_int I with the open-circuit curve of a
single LiPo cell and a current I = I_idle + I_hover (T / m g)^1.5 (electrical
power grows like thrust^1.5 for rotors).  A full pack reads ~4.1 V at rest
and ~3.75 V in hover, and lasts ~7 min of hover.  ``pm.state``, the filtered
``pm.vbat`` and ``pm.batteryLevel`` (the firmware's LiPo charge table, 10 %
steps) are derived from it.  Vectorised over the swarm.
"""

from __future__ import annotations

import numpy as np

CAPACITY = 0.250 * 3600.0  # A s
R_INTERNAL = 0.15  # ohm
I_IDLE = 0.1  # A, electronics and radio
I_HOVER = 2.0  # A, all four motors at hover thrust
# open-circuit voltage vs state of charge (0..1)
SOC_POINTS = np.array([0.0, 0.05, 0.1, 0.2, 0.4, 0.6, 0.8, 0.9, 1.0])
OCV_POINTS = np.array([3.0, 3.5, 3.68, 3.74, 3.82, 3.92, 4.02, 4.1, 4.2])
# firmware LiPoTypicalChargeCurve (pm_stm32f4.c): 0 %, 10 %, ..., 90 %
CHARGE_CURVE = np.array([3.00, 3.78, 3.83, 3.87, 3.89, 3.92, 3.96, 4.00, 4.04, 4.10])
FILTER_TIME = 1.0  # s, low-pass of the reported voltage
LOW_POWER_DELAY = 5.0  # s below pm.lowVoltage before pm.state = lowPower


class Batteries:
    def __init__(self, count: int, soc: float = 0.9):
        self.count = count
        self.soc = np.full(count, soc)
        self.voltage = np.interp(self.soc, SOC_POINTS, OCV_POINTS) - R_INTERNAL * I_IDLE
        self.current = np.full(count, I_IDLE)
        self.low_time = np.zeros(count)
        self.state = np.zeros(count, dtype=np.int8)

    def update(self, thrust_ratio: np.ndarray, dt: float, low_voltage: np.ndarray) -> None:
        """Advance dt (s) with collective thrust / hover thrust per drone."""
        ratio = np.maximum(thrust_ratio, 0.0)
        self.current = I_IDLE + I_HOVER * ratio * np.sqrt(ratio)
        self.soc = np.maximum(self.soc - self.current * dt / CAPACITY, 0.0)
        v = np.interp(self.soc, SOC_POINTS, OCV_POINTS) - R_INTERNAL * self.current
        self.voltage += (v - self.voltage) * min(dt / FILTER_TIME, 1.0)
        below = self.voltage < low_voltage
        self.low_time = np.where(below, self.low_time + dt, 0.0)
        self.state = np.where(self.low_time > LOW_POWER_DELAY, 3, 0).astype(np.int8)

    @property
    def level(self) -> np.ndarray:
        """pm.batteryLevel, % (firmware: table index * 10)."""
        idx = np.searchsorted(CHARGE_CURVE, self.voltage, side="left")
        return np.clip(idx, 0, 9) * 10
