"""Physical constants shared by the model, the stability measures and the plant."""

GRAVITY = 9.81
"""Gravitational acceleration, m/s^2 (along -z of {A})."""
