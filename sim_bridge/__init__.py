"""sim_bridge: a Python quadrotor SITL and the plants the companion flies in-process."""

__all__: list[str] = []
