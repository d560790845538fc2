"""Units, axes and time: stated once, tested once.

Units
    SI in every payload: N, N m, m, rad, m/s^2, rad/s, s. Field names carry units where a
    reader could guess wrong (``cop_x_m``, ``torque_nm``, ``rate_hz``).
Axes (lab frame)
    Right-handed, origin at the centre of the force-plate surface: ``x`` anterior (A-P,
    forwards), ``y`` medial-lateral (to the subject's left), ``z`` up.
Ground reaction force
    ``grf_*`` is the force of the ground *on the subject* in lab axes (standing: ``grf_z`` is
    about +m g). The plate itself feels ``-grf``.
Joint angles
    Relative angles, positive when the body above the joint leans backwards (towards -x);
    this is the sign of the pendulum models in ``biomech``.
Foot-force angle
    ``q = -grf_x / grf_z`` (= plate reading Fx / Fz), so that ``cop_x = z_IP q`` for forces
    through a fixed point at height ``z_IP``.
Time
    Integer nanoseconds. ``log_time`` is the host receive time on a wall clock derived from a
    monotonic base fixed at session start; ``publish_time`` is the device's own timestamp
    mapped to host time (or the host time when the device has none). Raw device counters stay
    in the payload.
"""

from __future__ import annotations

GRAVITY = 9.80665
"""Standard gravity [m/s^2] for unit conversion (g -> m/s^2). Models use their own value."""

AXES = {"x": "anterior", "y": "left (medial-lateral)", "z": "up"}

NS_PER_S = 1_000_000_000
