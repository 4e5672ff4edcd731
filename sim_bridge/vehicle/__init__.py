"""Vehicle plants (pure): point mass and 6-DOF quadrotor."""
