"""Unit conversions used across the package (SI inside; km/h and g only at the edges)."""

G = 9.80665  # standard gravity [m/s^2]: decelerations shown in g divide by it
KMH = 1.0 / 3.6  # [m/s] per [km/h]: a speed in km/h times KMH is the speed in m/s
