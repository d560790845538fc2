"""Knee-exoskeleton torque laws (the paper's Protocol A/B assistance), written once.

The same functions run inside the simulated subject (``biomech.simulate``) and, later, inside
the exoskeleton controller twin; every output is clamped to the actuator's peak torque.

Laws (per leg, torque on the knee joint, N m; angles in rad)
-------------------------------------------------------------
- Stiffness (quiet stance):  ``tau_e = -k_r theta_2``, with ``theta_2`` the knee's deviation
  from the natural stance.
- PD + gravity compensation (kneeling), exactly as printed in the paper ::

      tau_e = -k_p theta_2 - k_d theta_2' - gamma g [ m3/2 (l2 sin theta_2 - lc3 sin theta_3)
                                                      + m2 lc2 sin theta_2 ]

  with link 2 the thigh (mass ``m2``, length ``l2``, COM offset ``lc2``), link 3 the
  head-arms-trunk (``m3``, ``lc3``), ``theta_2`` the knee and ``theta_3`` the hip angle and
  ``gamma`` in (0, 1) the assistance weight. (It is the paper's simplified model of the
  gravity load, not the exact base gravity torque of the chain; we keep it as published.)

The planar models lump both legs into one knee joint, so the chain receives
``legs * tau_e`` (``legs = 2`` for the bilateral device).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

PEAK_TORQUE_NM = 35.0
"""Actuator peak torque per leg [N m] (quasi-direct-drive unit of the paper)."""
PEAK_VELOCITY_RAD_S = 16.2
"""Actuator peak speed [rad/s]."""

ExoMode = Literal["off", "transparent", "stiffness", "pd_gravity"]


def clamp_torque(tau: np.ndarray | float, limit: float = PEAK_TORQUE_NM) -> np.ndarray:
    """Clip torque to ``[-limit, limit]`` N m; NaN becomes 0 (never command an undefined torque)."""
    if limit < 0:
        raise ValueError(f"torque limit must be non-negative, got {limit}")
    t = np.nan_to_num(np.asarray(tau, dtype=float), nan=0.0, posinf=limit, neginf=-limit)
    return np.clip(t, -limit, limit)


def stiffness_torque(
    knee_angle: np.ndarray | float, k_r: float, *, limit: float = PEAK_TORQUE_NM
) -> np.ndarray:
    """Stiffness law ``tau_e = -k_r theta_2`` [N m], clamped; ``k_r`` in N m/rad."""
    return clamp_torque(-k_r * np.asarray(knee_angle, dtype=float), limit)


@dataclass(frozen=True)
class KneelingBody:
    """Body parameters used by the PD + gravity-compensation law (kg, m)."""

    thigh_mass: float  # m2
    thigh_length: float  # l2
    thigh_com: float  # lc2
    hat_mass: float  # m3
    hat_com: float  # lc3


def pd_gravity_torque(
    knee_angle: np.ndarray | float,
    knee_velocity: np.ndarray | float,
    hip_angle: np.ndarray | float,
    *,
    k_p: float,
    k_d: float,
    gamma: float,
    body: KneelingBody,
    gravity: float = 9.8,
    limit: float = PEAK_TORQUE_NM,
) -> np.ndarray:
    """PD + gravity-compensation law of the paper (see module docstring) [N m], clamped."""
    th2 = np.asarray(knee_angle, dtype=float)
    th3 = np.asarray(hip_angle, dtype=float)
    load = 0.5 * body.hat_mass * (body.thigh_length * np.sin(th2) - body.hat_com * np.sin(th3))
    load = load + body.thigh_mass * body.thigh_com * np.sin(th2)
    tau = -k_p * th2 - k_d * np.asarray(knee_velocity, dtype=float) - gamma * gravity * load
    return clamp_torque(tau, limit)


@dataclass(frozen=True)
class ExoLaw:
    """An exoskeleton setting applied to a chain's knee joint.

    Parameters
    ----------
    mode : {"off", "transparent", "stiffness", "pd_gravity"}
        ``off`` and ``transparent`` apply no torque (transparent = motor follows the leg).
    knee_index, hip_index : int
        Joint indices of the knee and hip in the chain (stance TIP: 1, 2; kneeling DIP: 0, 1).
    k_r : float
        Stiffness [N m/rad] (mode ``stiffness``).
    k_p, k_d, gamma : float
        PD gains [N m/rad, N m s/rad] and gravity weight (mode ``pd_gravity``).
    body : KneelingBody or None
        Required for ``pd_gravity``.
    legs : int
        Number of actuated legs lumped into the planar knee.
    limit : float
        Per-leg torque clamp [N m].
    """

    mode: ExoMode = "off"
    knee_index: int = 1
    hip_index: int = 2
    k_r: float = 0.0
    k_p: float = 0.0
    k_d: float = 0.0
    gamma: float = 0.0
    body: KneelingBody | None = None
    legs: int = 2
    limit: float = PEAK_TORQUE_NM
    gravity: float = 9.8

    def __post_init__(self) -> None:
        if self.mode not in ("off", "transparent", "stiffness", "pd_gravity"):
            raise ValueError(f"unknown exoskeleton mode {self.mode!r}")
        if self.mode == "pd_gravity" and self.body is None:
            raise ValueError("mode 'pd_gravity' needs the kneeling body parameters")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma must lie in [0, 1], got {self.gamma}")
        if min(self.k_r, self.k_p, self.k_d) < 0:
            raise ValueError("exoskeleton gains must be non-negative")

    @property
    def active(self) -> bool:
        return self.mode in ("stiffness", "pd_gravity")

    def per_leg_torque(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Per-leg knee torque [N m] for joint states ``q``, ``qd`` of shape (..., n)."""
        q = np.asarray(q, dtype=float)
        qd = np.asarray(qd, dtype=float)
        knee = q[..., self.knee_index]
        if self.mode == "stiffness":
            return stiffness_torque(knee, self.k_r, limit=self.limit)
        if self.mode == "pd_gravity":
            assert self.body is not None
            return pd_gravity_torque(
                knee,
                qd[..., self.knee_index],
                q[..., self.hip_index],
                k_p=self.k_p,
                k_d=self.k_d,
                gamma=self.gamma,
                body=self.body,
                gravity=self.gravity,
                limit=self.limit,
            )
        return np.zeros(q.shape[:-1])

    def joint_torques(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Torque vector on the chain's joints [N m], shape (..., n)."""
        q = np.asarray(q, dtype=float)
        tau = np.zeros_like(q)
        tau[..., self.knee_index] = self.legs * self.per_leg_torque(q, qd)
        return tau

    def linear_gain(self, n: int) -> np.ndarray:
        """Unclamped small-angle law as ``tau = E x`` with ``x = [q; q']`` (n x 2n).

        Stiffness: ``E[knee, knee] = -legs k_r``. PD + gravity: ``sin`` linearised, giving
        ``-legs [k_p + gamma g (m3 l2/2 + m2 lc2)]`` on the knee angle,
        ``+legs gamma g m3 lc3/2`` on the hip angle and ``-legs k_d`` on the knee velocity.
        """
        E = np.zeros((n, 2 * n))
        k = self.knee_index
        if self.mode == "stiffness":
            E[k, k] = -self.legs * self.k_r
        elif self.mode == "pd_gravity":
            assert self.body is not None
            b = self.body
            E[k, k] = -self.legs * (
                self.k_p
                + self.gamma * self.gravity * (0.5 * b.hat_mass * b.thigh_length
                                               + b.thigh_mass * b.thigh_com)
            )
            hip_load = 0.5 * b.hat_mass * b.hat_com
            E[k, self.hip_index] = self.legs * self.gamma * self.gravity * hip_load
            E[k, n + k] = -self.legs * self.k_d
        return E
