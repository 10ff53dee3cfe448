"""The loopback tools: the demo, the benchmarks and the paper study, run on the simulator (sitl_tests).

They reach the user as `safer-splat` commands through the entry point `safer_splat.commands`
(loopback.commands); the drone's package (companion) never imports this one. May import: companion,
filter, mapping, sitl_tests.
"""
