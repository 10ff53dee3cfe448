"""The asyncio MAVLink companion daemon: links, routing, setpoint interception, control loop, CLI."""
