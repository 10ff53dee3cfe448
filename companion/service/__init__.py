"""The daemon as a process: structured logging, systemd notification, asyncio timeouts that keep cancellation,
calls on daemon threads, the status file, rate-limited log lines (throttle), and the way config sections are
declared and their errors worded (settings).

Imports nothing else of companion.
"""
