"""Box forecasters without learning: the CV/CA Kalman filters (the fast path and the online kernels), their
parameters and presets, the fused fitting objective, noise tuning, and the last-four extrapolator."""
