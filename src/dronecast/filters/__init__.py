"""Box forecasters without learning: the CV/CA Kalman filters (fast path and textbook oracle), their
parameters and presets, the fused fitting objective, noise tuning, and the last-four extrapolator."""
