"""The mission (pure): what the companion flies, whoever flies it. The workspace (the
geofence), the vehicle limits, the nominal path, the obstacles and the planner settings
(:mod:`companion.mission.models`); the declared movers' kinematics
(:mod:`companion.mission.world`); flight metrics against the mission's limits
(:mod:`companion.mission.metrics`). A simulation scenario (``sim_bridge.scenario``) is a
mission plus wind, a plant, a seed and a duration."""
