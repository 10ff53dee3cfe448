"""The daemon as a process: structured logging, systemd notification, asyncio timeouts that keep cancellation.

Imports nothing else of companion.
"""
