"""The tools around the daemon: the demo (sim-bridge and the companion flying a scenario
over loopback UDP), the benchmarks (``companion bench``), and the Mosquitto launcher the
demo, the benchmarks and the tests start brokers with. Nothing on the aircraft imports
this package: it builds on ``companion`` and ``sim_bridge``, never the other way."""
