"""The simulated robot: plant, disturbances, scenarios, sensor and IMU models, continuous and sampled runs, metrics."""
