"""Planar serial-chain inverted pendulum with N links pinned at its base joint.

Conventions (used everywhere in exolab's models)
------------------------------------------------
- Link ``k`` (0-based here, 1-based in the papers) has mass ``m_k`` [kg], length ``L_k`` [m],
  centre-of-mass offset ``c_k`` [m] measured from its *proximal* (lower) joint and inertia
  ``j_k`` [kg m^2] about its own centre of mass.
- Generalised coordinates are *relative* joint angles ``q`` [rad]; the absolute angle of link
  ``k`` from vertical is ``phi_k = sum_{i<=k} q_i``, i.e. ``phi = T q`` with ``T`` the
  lower-triangular matrix of ones.
- The position of the COM of link ``k`` is
  ``x_k = -(sum_{a<k} L_a sin phi_a + c_k sin phi_k)``,
  ``z_k =   sum_{a<k} L_a cos phi_a + c_k cos phi_k``,
  so a *positive* angle leans the body towards *negative* x (the sign of the reference models).
- Joint torque ``tau_i`` acts between link ``i-1`` (or the ground) and link ``i``.

Dynamics (derived from the Lagrangian ``T - V``)
------------------------------------------------
With lever arms ``r_{k,a} = L_a`` for ``a < k``, ``c_k`` for ``a = k`` and 0 otherwise,
``Lambda_ab = sum_k m_k r_ka r_kb`` and ``h_a = sum_k m_k r_ka``, the equations of motion in
absolute angles are ::

    M_abs(phi) phi'' + S(phi) phi'^2 - g h * sin(phi) = T^-T tau
    M_abs = Lambda * cos(phi_a - phi_b) + diag(j),   S = Lambda * sin(phi_a - phi_b)

and in relative angles ``M(q) q'' + C(q, q') q' + G(q) = tau`` with ``M = T' M_abs T``,
``C q' = T' S (phi')^2`` and ``G = -g T' (h * sin phi)``. Linearised about upright:
``M0 = T' (Lambda + diag j) T`` and ``dG/dq = -g T' diag(h) T``.

Ground reaction force on the body: ``Fx = m xcom''``, ``Fz = m (zcom'' + g)``; with a static
base the centre of pressure is ``cop = tau_base / Fz`` (the base joint at ground level).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

STANDARD_GRAVITY = 9.81
"""Gravity [m/s^2] used by the reference (MIT) code; the paper writes 9.8."""


@dataclass(frozen=True)
class Link:
    """One rigid link of the chain.

    Attributes
    ----------
    name : str
        Human-readable segment name (``"shank"``, ``"HAT"`` ...).
    mass : float
        Mass [kg].
    length : float
        Joint-to-joint length [m].
    com : float
        Distance of the link COM from its proximal joint [m].
    inertia : float
        Moment of inertia about the link COM [kg m^2].
    """

    name: str
    mass: float
    length: float
    com: float
    inertia: float

    def __post_init__(self) -> None:
        for attr in ("mass", "length", "inertia"):
            value = getattr(self, attr)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"link {self.name!r}: {attr} must be positive, got {value}")
        if not np.isfinite(self.com):
            raise ValueError(f"link {self.name!r}: com must be finite")


@dataclass(frozen=True)
class LinearModel:
    """Linearised open-loop model ``x' = A x + B u`` with ``x = [q; q']``.

    ``C`` and ``D`` give the two IP outputs ``y = [-Fx; tau_base] = C x + D u`` (N, N m).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray


@dataclass(frozen=True)
class SerialChain:
    """An N-link planar inverted pendulum pinned at its base joint.

    Parameters
    ----------
    links : sequence of Link
        From the base (proximal) link upwards.
    gravity : float
        Gravitational acceleration [m/s^2].
    joint_names : sequence of str, optional
        Names of the joints (base first), e.g. ``("ankle", "knee", "hip")``.
    """

    links: tuple[Link, ...]
    gravity: float = STANDARD_GRAVITY
    joint_names: tuple[str, ...] = ()
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "links", tuple(self.links))
        if not 1 <= len(self.links) <= 6:
            raise ValueError(f"a chain needs 1 to 6 links, got {len(self.links)}")
        if not self.joint_names:
            names = tuple(f"joint{i + 1}" for i in range(len(self.links)))
            object.__setattr__(self, "joint_names", names)
        elif len(self.joint_names) != len(self.links):
            raise ValueError("joint_names must name one joint per link")
        if not np.isfinite(self.gravity) or self.gravity <= 0:
            raise ValueError(f"gravity must be positive, got {self.gravity}")

    # ------------------------------------------------------------------ geometry
    @property
    def n(self) -> int:
        """Number of links (= joints = degrees of freedom)."""
        return len(self.links)

    @property
    def total_mass(self) -> float:
        """Sum of the link masses [kg]."""
        return float(sum(link.mass for link in self.links))

    @property
    def masses(self) -> np.ndarray:
        return np.array([link.mass for link in self.links])

    @property
    def lengths(self) -> np.ndarray:
        return np.array([link.length for link in self.links])

    @property
    def coms(self) -> np.ndarray:
        return np.array([link.com for link in self.links])

    @property
    def inertias(self) -> np.ndarray:
        return np.array([link.inertia for link in self.links])

    @property
    def T(self) -> np.ndarray:
        """Relative-to-absolute angle map: ``phi = T q`` (lower-triangular ones)."""
        return np.tril(np.ones((self.n, self.n)))

    @property
    def lever_arms(self) -> np.ndarray:
        """Matrix ``r[k, a]``: lever arm of link ``a``'s angle on the COM of link ``k`` [m]."""
        r = np.zeros((self.n, self.n))
        for k in range(self.n):
            r[k, :k] = self.lengths[:k]
            r[k, k] = self.coms[k]
        return r

    @property
    def mass_moments(self) -> np.ndarray:
        """``h_a = sum_k m_k r_ka`` [kg m]: first mass moment carried by absolute angle ``a``."""
        return self.masses @ self.lever_arms

    @property
    def coupling(self) -> np.ndarray:
        """``Lambda_ab = sum_k m_k r_ka r_kb`` [kg m^2]."""
        r = self.lever_arms
        return r.T @ (self.masses[:, None] * r)

    def com_height_upright(self) -> float:
        """Height of the whole-body COM above the base joint when upright [m]."""
        return float(self.mass_moments.sum() / self.total_mass)

    # ------------------------------------------------------------------ nonlinear dynamics
    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Mass matrix ``M(q)`` in relative coordinates [kg m^2]; ``q`` shape (n,) or (..., n)."""
        phi = np.asarray(q) @ self.T.T
        diff = phi[..., :, None] - phi[..., None, :]
        m_abs = self.coupling * np.cos(diff) + np.diag(self.inertias)
        return self.T.T @ m_abs @ self.T

    def coriolis_vector(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Velocity-product torques ``C(q, q') q'`` [N m]."""
        phi = np.asarray(q) @ self.T.T
        phid = np.asarray(qd) @ self.T.T
        diff = phi[..., :, None] - phi[..., None, :]
        s = self.coupling * np.sin(diff)
        abs_terms = np.einsum("...ab,...b->...a", s, phid**2)
        return abs_terms @ self.T

    def coriolis_matrix(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """A matrix ``C(q, q')`` with ``C q' = coriolis_vector(q, q')`` (single state)."""
        q = np.asarray(q, dtype=float)
        phi = self.T @ q
        phid = self.T @ np.asarray(qd, dtype=float)
        s = self.coupling * np.sin(phi[:, None] - phi[None, :])
        return self.T.T @ s @ np.diag(phid) @ self.T

    def gravity_torque(self, q: np.ndarray) -> np.ndarray:
        """Gravity vector ``G(q) = -g T' (h * sin(T q))`` [N m] (moves to the left-hand side)."""
        phi = np.asarray(q) @ self.T.T
        return (-self.gravity * self.mass_moments * np.sin(phi)) @ self.T

    def forward_dynamics(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Joint accelerations ``q'' = M^-1 (tau - C q' - G)`` [rad/s^2]; batched over ``...``."""
        rhs = np.asarray(tau) - self.coriolis_vector(q, qd) - self.gravity_torque(q)
        return np.linalg.solve(self.mass_matrix(q), rhs[..., None])[..., 0]

    def energy(self, q: np.ndarray, qd: np.ndarray) -> float:
        """Total mechanical energy (kinetic + potential above the base) [J]."""
        m = self.mass_matrix(q)
        kinetic = 0.5 * float(np.asarray(qd) @ m @ np.asarray(qd))
        phi = self.T @ np.asarray(q)
        potential = self.gravity * float(self.mass_moments @ np.cos(phi))
        return kinetic + potential

    # ------------------------------------------------------------------ kinematics / outputs
    def com_position(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Whole-body COM ``(x, z)`` [m] relative to the base joint."""
        phi = np.asarray(q) @ self.T.T
        h = self.mass_moments / self.total_mass
        return -(np.sin(phi) @ h), np.cos(phi) @ h

    def com_velocity(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """COM velocity ``(x', z')`` [m/s]."""
        phi = np.asarray(q) @ self.T.T
        phid = np.asarray(qd) @ self.T.T
        h = self.mass_moments / self.total_mass
        return -((np.cos(phi) * phid) @ h), -((np.sin(phi) * phid) @ h)

    def com_acceleration(
        self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """COM acceleration ``(x'', z'')`` [m/s^2]."""
        phi = np.asarray(q) @ self.T.T
        phid = np.asarray(qd) @ self.T.T
        phidd = np.asarray(qdd) @ self.T.T
        h = self.mass_moments / self.total_mass
        s, c = np.sin(phi), np.cos(phi)
        xdd = -((c * phidd - s * phid**2) @ h)
        zdd = -((s * phidd + c * phid**2) @ h)
        return xdd, zdd

    # ------------------------------------------------------------------ linearisation
    def linearize(self) -> LinearModel:
        """Open-loop linear model about upright, with the IP outputs ``[-Fx, tau_base]``.

        ``A = [[0, I], [-M0^-1 KG, 0]]``, ``B = [[0], [M0^-1]]`` with ``KG = dG/dq``.
        ``-Fx = h' T q''`` gives ``C1 = [0, h'T] A`` and ``D1 = [0, h'T] B``; the base torque
        is the input itself: ``C2 = 0``, ``D2 = e1'``.
        """
        if "linear" in self._cache:
            return self._cache["linear"]
        n = self.n
        m0 = self.mass_matrix(np.zeros(n))
        kg = -self.gravity * self.T.T @ np.diag(self.mass_moments) @ self.T
        m0_inv = np.linalg.inv(m0)
        a = np.zeros((2 * n, 2 * n))
        a[:n, n:] = np.eye(n)
        a[n:, :n] = -m0_inv @ kg
        b = np.zeros((2 * n, n))
        b[n:, :] = m0_inv
        row = np.concatenate([np.zeros(n), self.mass_moments @ self.T])
        c = np.vstack([row @ a, np.zeros(2 * n)])
        d = np.vstack([row @ b, np.eye(n)[0]])
        model = LinearModel(A=a, B=b, C=c, D=d)
        self._cache["linear"] = model
        return model

    def gravity_stiffness(self) -> np.ndarray:
        """``KG = dG/dq`` at upright [N m/rad] (negative definite: gravity destabilises)."""
        return -self.gravity * self.T.T @ np.diag(self.mass_moments) @ self.T

    def com_jacobian_x(self) -> np.ndarray:
        """Linear map ``xcom = J q`` at upright [m/rad]."""
        return -(self.mass_moments @ self.T) / self.total_mass


def chain_from_arrays(
    masses: Sequence[float],
    lengths: Sequence[float],
    coms: Sequence[float],
    inertias: Sequence[float],
    *,
    names: Sequence[str] | None = None,
    joint_names: Sequence[str] | None = None,
    gravity: float = STANDARD_GRAVITY,
) -> SerialChain:
    """Build a :class:`SerialChain` from per-link arrays (base link first)."""
    sizes = {len(masses), len(lengths), len(coms), len(inertias)}
    if len(sizes) != 1:
        raise ValueError("masses, lengths, coms and inertias must have one entry per link")
    names = list(names) if names is not None else [f"link{i + 1}" for i in range(len(masses))]
    links = tuple(
        Link(nm, float(m), float(L), float(c), float(j))
        for nm, m, L, c, j in zip(names, masses, lengths, coms, inertias, strict=True)
    )
    return SerialChain(links, gravity=gravity, joint_names=tuple(joint_names or ()))
