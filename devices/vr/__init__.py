"""VR scene (Unity app on the VR PC) over Zenoh; the contract is :mod:`scenes_spec.vr`.

Modules
-------
driver
    :class:`~devices.vr.driver.VRDriver`: commands with acks and latency, stream samples,
    presence via liveliness.
twin
    :class:`~devices.vr.twin.VRSceneTwin`: headless scene peer with a simulated welder.
scene
    The scene's state machine, plate and ink (pure).
welder
    The simulated welder (pure, seeded).
factory
    ``driver_from_config`` / ``twin_from_config``.
"""
