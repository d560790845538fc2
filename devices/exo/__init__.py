"""Knee exoskeleton (bilateral QDD actuators run by a Teensy; the host talks CAN to it).

Modules
-------
exo.dbc
    The host <-> controller protocol (message IDs, rates, value tables, comments).
codec
    Pure frames <-> typed messages: checksum, rolling counters, range checks, decode stats.
safety
    Host-side limits (never above the hardware peak) and mode gating.
driver
    ``ExoDriver``: python-can transport, 50 Hz heartbeat, supervised notifier, acknowledged
    commands, telemetry samples.
twin
    ``ExoControllerTwin``: the controller side (>= 500 Hz loop, ``biomech.exo`` laws, clamps,
    motor and thermal models, faults, the 100 ms heartbeat watchdog).
logs
    Offline decoding of CAN captures (candump, ASC, BLF...).
factory
    Driver and twin from configuration tables.
bench
    Control-loop timing benchmark of the twin.

The package imports nothing heavy itself; import the module you need.
"""
