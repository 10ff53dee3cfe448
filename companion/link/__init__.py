"""The MAVLink link layer: endpoints (UDP, TCP, serial), framing, routing, signing, telemetry logs.

Bytes in, frames out, frames routed to the endpoints that should see them, unchanged. It knows nothing of
setpoints or maps. settings declares the config sections vehicle, ground_stations and companion.
May import: companion.service.
"""
