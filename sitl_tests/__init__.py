"""Simulated MAVLink loopback: a PX4-like vehicle, scenes with exact distances, simulated sensors."""
