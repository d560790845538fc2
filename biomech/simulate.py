"""Monte-Carlo simulation of the LQR-controlled pendulum, linear (exact) and nonlinear.

Noise model: the joint-torque noise ``w`` is held constant over each output sample of
length ``dt`` (zero-order hold) and drawn as ``w_k ~ N(0, W)`` with ``W`` the spec's noise
covariance, independently per sample and trial. A seed makes every run reproducible.

Linear (``simulate_linear``)
    Exact discretisation of the closed loop ``x' = A_cl x + B (w + r)``::

        x_{k+1} = Phi x_k + Gamma (w_k + r_k),  Phi = e^{A_cl dt},  Gamma = int_0^dt e^{A_cl s} ds B

    computed from one matrix exponential of the augmented matrix ``[[A_cl, B], [0, 0]] dt``.
    ``r_k`` is the exoskeleton clamp residual ``legs clip(tau_leg, +-limit) - legs tau_leg``
    (zero while the actuator stays below its peak torque, so the scheme is exact there).
    Vectorised over trials: one small matrix product per time step for all trials.

Nonlinear (``simulate_nonlinear``)
    The full ``M(q) q'' + C(q, q') q' + G(q) = tau`` with ``tau = -K x + w + tau_exo(q, q')``
    (the exoskeleton law with its sines and clamp), integrated with classical RK4 (or
    semi-implicit Euler) at ``dt_internal`` and sampled every ``dt``; the gain ``K`` comes
    from the linearisation. At small noise it agrees with the linear simulation (tested).

Outputs (arrays of shape (trials, samples)): joint angles/velocities, ground reaction force
on the body ``fx = m xcom''``, ``fz = m (zcom'' + g)``, base-joint torque, centre of pressure
``cop = tau_base / fz`` [m], foot-force angle ``q_f = -fx / fz`` [rad], COM position,
velocity and acceleration, and the exoskeleton torque per leg.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import linalg, signal

from .ipmodel import ModelSpec, closed_loop
from .lqr import noise_covariance


@dataclass(frozen=True)
class SimulationResult:
    """Simulated trials; every array has shape (trials, samples) unless noted."""

    time_s: np.ndarray  # (samples,)
    q: np.ndarray  # (trials, samples, n) joint angles [rad]
    qd: np.ndarray  # (trials, samples, n) joint velocities [rad/s]
    fx: np.ndarray  # horizontal ground reaction force on the body [N]
    fz: np.ndarray  # vertical ground reaction force [N]
    tau_base: np.ndarray  # base-joint torque (human + exoskeleton) [N m]
    cop: np.ndarray  # centre of pressure relative to the base joint [m]
    com_x: np.ndarray  # COM horizontal position [m]
    com_z: np.ndarray  # COM height above the base joint [m]
    com_vx: np.ndarray  # COM horizontal velocity [m/s]
    com_ax: np.ndarray  # COM horizontal acceleration [m/s^2]
    exo_torque: np.ndarray  # exoskeleton torque per leg [N m]
    fs: float

    @property
    def force_angle(self) -> np.ndarray:
        """``q_f = -fx / fz`` [rad]: ``cop = zIP q_f`` (the plate-reading ``Fx/Fz``)."""
        return -self.fx / self.fz


def _noise_factor(W: np.ndarray) -> np.ndarray:
    """A matrix ``S`` with ``S S' = W`` for PSD ``W`` (eigen-decomposition square root)."""
    vals, vecs = np.linalg.eigh(W)
    return vecs * np.sqrt(np.clip(vals, 0.0, None))


def draw_noise(
    W: np.ndarray, trials: int, samples: int, seed: int | None
) -> np.ndarray:
    """Joint-torque noise ``(trials, samples, n)`` with per-sample covariance ``W``."""
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((trials * samples, W.shape[0]))
    return (z @ _noise_factor(W).T).reshape(trials, samples, W.shape[0])


def discretize(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold ``(Phi, Gamma)`` from ``expm([[A, B], [0, 0]] dt)``."""
    n, m = B.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = A
    aug[:n, n:] = B
    e = linalg.expm(aug * dt)
    return e[:n, :n], e[:n, n:]


def _propagate_modal(
    phi: np.ndarray, gamma: np.ndarray, w: np.ndarray, x0: np.ndarray
) -> np.ndarray:
    """States ``x_k`` (trials, samples, n2) of ``x_{k+1} = Phi x_k + Gamma w_k`` from ``x_0``.

    Diagonalising ``Phi = V diag(lambda) V^-1`` decouples the recursion into scalar modes
    ``z_{k+1} = lambda z_k + e_k`` with ``e = V^-1 Gamma w``; each mode runs as one IIR filter
    (``scipy.signal.lfilter``) over all trials at once. Falls back to a time loop when ``V``
    is ill-conditioned (a defective or nearly defective ``Phi``).
    """
    trials, samples, _ = w.shape
    n2 = phi.shape[0]
    lam, V = np.linalg.eig(phi)
    if np.linalg.cond(V) > 1e8:
        return _propagate_loop(phi, _rows_times(w, gamma.T), x0)
    V_inv = np.linalg.inv(V)
    tol = 1e-12 * np.abs(lam)
    real_modes = np.flatnonzero(np.abs(lam.imag) <= tol)
    pair_modes = np.flatnonzero(lam.imag > tol)  # one of each conjugate pair
    if real_modes.size + 2 * pair_modes.size != n2:
        return _propagate_loop(phi, _rows_times(w, gamma.T), x0)
    flat_w = w.reshape(-1, w.shape[-1])
    states = np.zeros((trials * samples, n2))
    for modes, dtype, weight in ((real_modes, float, 1.0), (pair_modes, complex, 2.0)):
        if modes.size == 0:
            continue
        # Real modes run in real arithmetic; a conjugate pair's states are conjugate, so one
        # mode of each pair is filtered and contributes 2 Re(v z).
        to_modal = V_inv[modes] @ gamma
        lam_m = lam[modes]
        if dtype is float:
            to_modal, lam_m = to_modal.real, lam_m.real
        e = (flat_w @ to_modal.T).T.reshape(modes.size, trials, samples)
        z0 = np.asarray(x0) @ V_inv[modes].T  # (trials, modes)
        if dtype is float:
            z0 = z0.real
        z = np.empty((trials, samples, modes.size), dtype=dtype)
        z[:, 0] = z0
        for m in range(modes.size):
            # filtered_k = z_{k+1}: the drive of sample k reaches the state of sample k + 1.
            filtered, _ = signal.lfilter(
                [1.0], [1.0, -lam_m[m]], e[m, :, :-1], axis=1, zi=(lam_m[m] * z0[:, m])[:, None]
            )
            z[:, 1:, m] = filtered
        back = weight * V[:, modes].T
        if dtype is float:
            back = back.real
        states += (z.reshape(-1, modes.size) @ back).real
    return states.reshape(trials, samples, n2)


def _rows_times(a: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``a @ M`` over the last axis as one 2-D BLAS product (fast for many tiny rows)."""
    return (a.reshape(-1, a.shape[-1]) @ M).reshape(*a.shape[:-1], M.shape[1])


def _propagate_loop(phi: np.ndarray, drive: np.ndarray, x0: np.ndarray) -> np.ndarray:
    trials, samples, n2 = drive.shape
    states = np.empty((trials, samples, n2))
    x = np.array(x0, dtype=float)
    phi_t = phi.T
    for k in range(samples):
        states[:, k] = x
        x = x @ phi_t + drive[:, k]
    return states


def _propagate_clamped(phi, gamma, drive, x0, exo, E_leg, n):
    """Time loop with the exoskeleton clamp residual fed back as an input (saturation)."""
    trials, samples, n2 = drive.shape
    states = np.empty((trials, samples, n2))
    residual = np.zeros((trials, samples, n))
    x = np.array(x0, dtype=float)
    phi_t, gamma_t = phi.T, gamma.T
    for k in range(samples):
        states[:, k] = x
        step = drive[:, k]
        tau_leg = x @ E_leg
        clipped = np.clip(tau_leg, -exo.limit, exo.limit)
        if np.any(clipped != tau_leg):
            r = np.zeros((trials, n))
            r[:, exo.knee_index] = exo.legs * (clipped - tau_leg)
            residual[:, k] = r
            step = step + r @ gamma_t
        x = x @ phi_t + step
    return states, residual


def _check_run(duration_s: float, fs: float, trials: int) -> int:
    if fs <= 0 or duration_s <= 0 or trials < 1:
        raise ValueError(f"need fs > 0, duration > 0 and trials >= 1 (got {fs}, {duration_s}, "
                         f"{trials})")
    return int(round(duration_s * fs))


def simulate_linear(
    spec: ModelSpec,
    *,
    duration_s: float = 50.0,
    fs: float = 100.0,
    trials: int = 30,
    seed: int | None = 0,
    x0: np.ndarray | None = None,
) -> SimulationResult:
    """Linear closed-loop simulation with exact discretisation (see module docstring)."""
    samples = _check_run(duration_s, fs, trials)
    body = spec.body
    chain = body.chain
    n = chain.n
    cl = closed_loop(spec)
    W = noise_covariance(spec.noise)
    dt = 1.0 / fs
    phi, gamma = discretize(cl.A, cl.B, dt)
    w = draw_noise(W, trials, samples, seed)

    exo = spec.exo if spec.exo is not None and spec.exo.active else None
    E_leg = exo.linear_gain(n)[exo.knee_index] / exo.legs if exo else None

    x_init = np.zeros((trials, 2 * n)) if x0 is None else np.broadcast_to(x0, (trials, 2 * n))
    states = _propagate_modal(phi, gamma, w, x_init)
    residual = np.zeros((trials, samples, n))
    if exo is not None:
        tau_leg = _rows_times(states, E_leg[:, None])[..., 0]
        if np.any(np.abs(tau_leg) > exo.limit):
            drive = _rows_times(w, gamma.T)
            states, residual = _propagate_clamped(phi, gamma, drive, x_init, exo, E_leg, n)

    u = w + residual
    y = _rows_times(states, cl.C.T) + _rows_times(u, cl.D.T)  # [-Fx, tau_base]
    q, qd = states[..., :n], states[..., n:]
    mass = chain.total_mass
    fx = -y[..., 0]
    fz = np.full_like(fx, mass * chain.gravity)
    jx = chain.com_jacobian_x()
    exo_torque = np.zeros(fx.shape)
    if exo is not None:
        tau_leg = _rows_times(states, E_leg[:, None])[..., 0]
        exo_torque = np.clip(tau_leg, -exo.limit, exo.limit)
    return SimulationResult(
        time_s=np.arange(samples) * dt,
        q=q,
        qd=qd,
        fx=fx,
        fz=fz,
        tau_base=y[..., 1],
        cop=y[..., 1] / fz,
        com_x=_rows_times(np.ascontiguousarray(q), jx[:, None])[..., 0],
        com_z=np.full_like(fx, chain.com_height_upright()),
        com_vx=_rows_times(np.ascontiguousarray(qd), jx[:, None])[..., 0],
        com_ax=fx / mass,
        exo_torque=exo_torque,
        fs=fs,
    )


def simulate_nonlinear(
    spec: ModelSpec,
    *,
    duration_s: float = 10.0,
    fs: float = 100.0,
    trials: int = 1,
    seed: int | None = 0,
    dt_internal: float = 1e-3,
    method: str = "rk4",
    x0: np.ndarray | None = None,
    noise: np.ndarray | None = None,
) -> SimulationResult:
    """Nonlinear simulation with a fixed-step integrator (see module docstring).

    ``noise`` (trials, samples, n) may be given to reuse the exact draw of a linear run.
    """
    samples = _check_run(duration_s, fs, trials)
    if method not in ("rk4", "semi-implicit-euler"):
        raise ValueError(f"method must be 'rk4' or 'semi-implicit-euler', got {method!r}")
    chain = spec.body.chain
    n = chain.n
    cl = closed_loop(spec)
    K = cl.K
    W = noise_covariance(spec.noise)
    w = draw_noise(W, trials, samples, seed) if noise is None else np.asarray(noise, float)
    if w.shape != (trials, samples, n):
        raise ValueError(f"noise must have shape {(trials, samples, n)}, got {w.shape}")
    dt = 1.0 / fs
    substeps = max(1, int(round(dt / dt_internal)))
    h = dt / substeps
    exo = spec.exo if spec.exo is not None and spec.exo.active else None

    def torques(q: np.ndarray, qd: np.ndarray, wk: np.ndarray) -> np.ndarray:
        tau = -(np.concatenate([q, qd], axis=-1) @ K.T) + wk
        if exo is not None:
            tau = tau + exo.joint_torques(q, qd)
        return tau

    def accel(q: np.ndarray, qd: np.ndarray, wk: np.ndarray) -> np.ndarray:
        return chain.forward_dynamics(q, qd, torques(q, qd, wk))

    x = np.zeros((trials, 2 * n)) if x0 is None else np.broadcast_to(x0, (trials, 2 * n)).copy()
    q, qd = x[:, :n].copy(), x[:, n:].copy()
    Q = np.empty((trials, samples, n))
    QD = np.empty_like(Q)
    QDD = np.empty_like(Q)
    TAU = np.empty_like(Q)
    for k in range(samples):
        wk = w[:, k]
        Q[:, k], QD[:, k] = q, qd
        TAU[:, k] = torques(q, qd, wk)
        QDD[:, k] = chain.forward_dynamics(q, qd, TAU[:, k])
        for _ in range(substeps):
            if method == "rk4":
                a1 = accel(q, qd, wk)
                q2, v2 = q + 0.5 * h * qd, qd + 0.5 * h * a1
                a2 = accel(q2, v2, wk)
                q3, v3 = q + 0.5 * h * v2, qd + 0.5 * h * a2
                a3 = accel(q3, v3, wk)
                q4, v4 = q + h * v3, qd + h * a3
                a4 = accel(q4, v4, wk)
                q = q + h / 6.0 * (qd + 2 * v2 + 2 * v3 + v4)
                qd = qd + h / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
            else:
                qd = qd + h * accel(q, qd, wk)
                q = q + h * qd
        if not np.all(np.isfinite(q)):
            raise FloatingPointError(f"nonlinear simulation diverged at t = {k * dt:.2f} s")

    mass = chain.total_mass
    xdd, zdd = chain.com_acceleration(Q, QD, QDD)
    com_x, com_z = chain.com_position(Q)
    com_vx, _ = chain.com_velocity(Q, QD)
    fx = mass * xdd
    fz = mass * (zdd + chain.gravity)
    tau_base = TAU[..., 0]
    exo_torque = exo.per_leg_torque(Q, QD) if exo is not None else np.zeros(fx.shape)
    return SimulationResult(
        time_s=np.arange(samples) * dt,
        q=Q,
        qd=QD,
        fx=fx,
        fz=fz,
        tau_base=tau_base,
        cop=tau_base / fz,
        com_x=com_x,
        com_z=com_z,
        com_vx=com_vx,
        com_ax=xdd,
        exo_torque=exo_torque,
        fs=fs,
    )
