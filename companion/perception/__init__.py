"""The map the filter uses: the one it starts from, and the one the mapping worker grows from the sensors.

map_source loads the start map (a PLY prior, or a built-in scene through the scene registry), online_map
runs the worker process and hands its snapshots to the filter, pipeline wires sensor intake to the worker,
offline_map maps a recording without a vehicle. settings declares the config sections map and mapping.
May import: filter, mapping, companion.sensors, companion.service.
"""
