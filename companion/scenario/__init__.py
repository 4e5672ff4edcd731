"""Scenarios (pure): workspace, path, obstacles and their motion, wind, limits; metrics."""
