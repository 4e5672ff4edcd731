"""In-process simulation: the planner flying a plant with no sockets at all."""
