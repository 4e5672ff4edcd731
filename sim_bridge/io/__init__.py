"""asyncio edges of the SITL: the MQTT publisher of the world's obstacle feed.

Thin by design: everything that decides *what* is sent is pure and lives elsewhere
(:mod:`sim_bridge.broadcast` builds the payloads); these modules only move bytes, count
what went wrong and recover from it.
"""

__all__: list[str] = []
