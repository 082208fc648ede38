"""Firmware parameter schema, profiles and the Crazyflie vehicle model."""
