"""The SITL autopilot (sans-IO): PX4 and ArduPilot personalities driven by messages and
simulated time. No module here imports socket, asyncio or a clock."""
