"""Pure trajectory numerics: ordering, minimum snap, flatness, shapes, packing (no I/O)."""

from trajectories.polynomial import FlatOutputs, PiecewisePolynomial, Trajectory

__all__ = ["FlatOutputs", "PiecewisePolynomial", "Trajectory"]
