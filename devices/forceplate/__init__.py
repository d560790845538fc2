"""Force plate: wire codec, calibration, driver (TCP/serial bridge, Bertec SDK), twin.

Modules: ``codec`` (resynchronising parser and wrench maths, pure), ``calibration`` (scale,
offsets, tare), ``state`` (status-event state machine), ``timing`` (device -> host clock
mapping), ``decimate`` (anti-alias FIR to 100 Hz), ``transport`` (TCP and pyserial URLs),
``base`` (processing shared by the drivers), ``driver`` (wire protocol over TCP or serial),
``sdk_bertec`` (ctypes Bertec SDK), ``twin`` (simulated plate), ``factory`` (from
configuration), ``bench`` (parser and twin -> driver throughput). The wire contract itself
is :mod:`scenes_spec.forceplate_wire`. Nothing is imported here, so a real driver never pulls
in the twin (or ``biomech``).
"""
