"""The simulated subject behind the twins: a body that sways, in both planes, in real time.

Sagittal plane: the paper's LQR-controlled pendulum (stance TIP or kneeling DIP) with the
TOI's controller (Table 6 for stance), joint-torque noise held for ``noise_hold_s`` (10 ms, as
in the paper's 100 Hz simulations) and scaled by ``noise_scale_nm``.

Frontal plane (documented simpler model): the ankle-hip double pendulum with *frontal-plane*
de Leva inertias (``plane="frontal"``), an LQR with ``R = alpha diag(1, 1)`` and noise
``frontal_noise_ratio`` times the sagittal level. It provides the medial-lateral COP, force
and chest acceleration that the sway and acceleration ellipses need; it ignores the
four-bar geometry of two legs in the frontal plane.

The exoskeleton torque enters the knee as an *external input* (``set_exo_torque``), so a
controller twin running the torque law in its own loop closes the loop through the body. The
subject's own LQR is designed for the body with the device's linear law (the subject has
adapted to it). Without a controller twin, ``internal_exo=True`` applies the same law
(``biomech.exo``) inside the subject.

Outputs per internal step (lab frame: x anterior, y left, z up, origin at the plate centre):
ground reaction force on the subject ``grf_x/y/z`` [N], COP ``cop_x/y`` [m], chest
acceleration ``chest_acc_x/y/z`` [m/s^2] (kinematic, without gravity), trunk tilt
``trunk_pitch/roll`` [rad], knee angle and velocity [rad, rad/s]. When the subject has stepped
off (:meth:`step_off`) the plate sees no load.

Computation: both planes are linear time-invariant between events (the noise is held, the
external exo torque is constant within an :meth:`SimulatedSubject.advance` call), so they are
stacked into one block-diagonal system and every output is an affine function of state and
input. ``advance(steps)`` splits the block at the noise-hold boundaries and computes each
constant-input segment with one product by precomputed powers of the step matrix (about
1 us/step for blocks of 10 steps, against 20-26 us/step stepping one step at a time; the
outputs equal step-by-step stepping to rounding). With ``internal_exo`` (a state-dependent,
clamped law) the subject steps one step at a time.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from biomech.anthropometry import ankle_hip_lumped
from biomech.chain import Link, SerialChain
from biomech.exo import ExoLaw
from biomech.ipmodel import plant_matrices
from biomech.lqr import lqr, paper_R
from biomech.presets import TABLE6_STANCE, BodyModel, ControllerParams, body_model, default_exo_law
from biomech.simulate import discretize

Gait = Literal["stance", "kneeling"]

def _kneeling_sigma(toi: int) -> tuple[float, float]:
    knee = 0.3 if toi in (3, 4, 7, 8) else 1.0  # the device lowers the knee's noise
    gain = 1.3 if toi in (2, 4, 6, 8) else 1.0  # high elevation raises it
    return (knee * gain, gain)


KNEELING_CONTROLLERS: dict[int, ControllerParams] = {
    toi: ControllerParams(1e6, (0.5, 2.0), _kneeling_sigma(toi)) for toi in range(1, 9)
}
"""Kneeling DIP controllers per TOI. The paper prints none; our documented default follows its
stance findings: the device lowers the knee's neuromechanical noise (TOI 3, 4, 7, 8, as its
Table 6 does for stance) and high elevation (TOI 2, 4, 6, 8) raises the noise by 30 %."""


@dataclass
class SubjectConfig:
    """How the simulated subject behaves."""

    gait: Gait = "stance"
    toi: int = 1
    exo_on: bool = False
    internal_exo: bool = False
    noise_scale_nm: float = 2.5
    frontal_noise_ratio: float = 0.6
    noise_hold_s: float = 0.01
    dt_s: float = 0.001
    seed: int = 0
    mass_kg: float = 68.0
    height_m: float = 1.75
    ankle_x_m: float = -0.04  # ankle (or knee) behind the plate centre
    chest_fraction: float = 0.65  # chest IMU position along the top link
    subject_adapts: bool = False  # design the LQR for body + device (True) or body alone
    controller: ControllerParams | None = None
    exo_law: ExoLaw | None = field(default=None, repr=False)


@dataclass
class SubjectFrame:
    """Outputs of one block of steps; arrays of shape (steps,) (strided views of one array)."""

    t_ns: np.ndarray
    grf_x: np.ndarray
    grf_y: np.ndarray
    grf_z: np.ndarray
    cop_x: np.ndarray
    cop_y: np.ndarray
    chest_acc_x: np.ndarray
    chest_acc_y: np.ndarray
    chest_acc_z: np.ndarray
    trunk_pitch: np.ndarray
    trunk_roll: np.ndarray
    knee_angle: np.ndarray
    knee_velocity: np.ndarray
    loaded: bool


_OUTPUT_KEYS = ("grf_x", "grf_y", "grf_z", "cop_x", "cop_y", "chest_acc_x", "chest_acc_y",
                "chest_acc_z", "trunk_pitch", "trunk_roll", "knee_angle", "knee_velocity")
"""Per-step outputs in :class:`SubjectFrame` order (after ``t_ns``)."""
_N_OUTPUTS = len(_OUTPUT_KEYS)
_N_PLATE_OUTPUTS = 5  # grf_x .. cop_y: zero while the subject is off the plate
_MAX_SEGMENT = 100  # longest precomputed constant-input segment, steps
_MAX_FUSED = 16  # segments up to this long use one fused product


class _PlaneModel:
    """One plane's closed loop ``x' = (A - BK) x + B (w + tau_ext)`` stepped exactly."""

    def __init__(self, body: BodyModel, R: np.ndarray, design_exo: ExoLaw | None,
                 dt: float) -> None:
        self.body = body
        chain = body.chain
        self.n = chain.n
        lin = chain.linearize()
        A_design, B, _, _ = plant_matrices(body, design_exo)
        ctrl = lqr(A_design, B, None, R)
        self.K = ctrl.K
        self.A_cl = lin.A - lin.B @ ctrl.K
        self.B = lin.B
        self.phi, self.gamma = discretize(self.A_cl, lin.B, dt)
        self.x = np.zeros(2 * self.n)
        self.row = np.concatenate([np.zeros(self.n), chain.mass_moments @ chain.T])
        self.mass = chain.total_mass
        self.g = chain.gravity

    def step(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance one step with joint input ``u`` (noise + external torque); return (x, xdot).

        The plain one-step form (a reference; :meth:`SimulatedSubject.advance` uses the stacked
        tables of :class:`_BlockTables`).
        """
        x = self.x
        xdot = self.A_cl @ x + self.B @ u
        self.x = self.phi @ x + self.gamma @ u
        return x, xdot


class SimulatedSubject:
    """A subject standing or kneeling on the plate, swaying in two planes.

    :meth:`advance`, :meth:`set_condition` and :meth:`step_on` hold an internal lock, so two
    threads advancing the same subject serialise instead of corrupting its state (callers
    that need several calls to be atomic still hold their own lock). The state arrays
    ``sagittal.x`` and ``frontal.x`` are replaced, not overwritten, after every advance, so a
    reader that grabbed one sees a consistent snapshot.
    """

    def __init__(self, config: SubjectConfig | None = None, *, start_ns: int = 0) -> None:
        self.config = cfg = config or SubjectConfig()
        self.rng = np.random.default_rng(cfg.seed)
        self._lock = threading.Lock()
        self.t_ns = start_ns
        self.dt_ns = int(round(cfg.dt_s * 1e9))
        self._hold_steps = max(1, int(round(cfg.noise_hold_s / cfg.dt_s)))
        self._step_count = 0
        self.loaded = True
        self.exo_torque_nm = 0.0  # total (both legs) torque on the knee from a controller twin

        preset = "stance-tip" if cfg.gait == "stance" else "kneel-dip"
        self.sagittal_body = body_model(preset)
        self.knee_index = self.sagittal_body.knee_index
        if cfg.controller is not None:
            params = cfg.controller
        elif cfg.gait == "stance":
            params = TABLE6_STANCE.get(cfg.toi, TABLE6_STANCE[1])
        else:
            params = KNEELING_CONTROLLERS.get(cfg.toi, KNEELING_CONTROLLERS[1])
        self.params = params
        self.exo_law = cfg.exo_law or default_exo_law(self.sagittal_body, on=True)
        design_exo = self.exo_law if (cfg.exo_on and cfg.subject_adapts) else None
        self.sagittal = _PlaneModel(self.sagittal_body, paper_R(params.alpha, params.beta),
                                    design_exo, cfg.dt_s)
        self._sigma = np.asarray(params.sigma, dtype=float) * cfg.noise_scale_nm

        frontal = ankle_hip_lumped(cfg.mass_kg, cfg.height_m, plane="frontal")
        frontal_chain = SerialChain(
            (Link("legs", frontal.m1, frontal.L1, frontal.c1, frontal.j1),
             Link("HAT", frontal.m2, frontal.L2, frontal.c2, frontal.j2)),
            gravity=self.sagittal_body.chain.gravity, joint_names=("ankle", "hip"))
        frontal_body = BodyModel("frontal-dip", frontal_chain, frontal.L_COM, None, 1)
        self.frontal = _PlaneModel(frontal_body, paper_R(1e6, [1.0, 1.0]), None, cfg.dt_s)
        self._sigma_frontal = np.full(2, cfg.noise_scale_nm * cfg.frontal_noise_ratio)
        self._sigma_all = np.concatenate([self._sigma, self._sigma_frontal])
        self._v = np.zeros(self.sagittal.n + 2)  # held noise: [sagittal joints; frontal]

        # Kneeling: the shanks and feet lie on the plate behind the knee (static load).
        if cfg.gait == "kneeling":
            self.static_mass = 2 * (0.0433 + 0.0137) * cfg.mass_kg
            self.static_x = cfg.ankle_x_m - 0.2
        else:
            self.static_mass, self.static_x = 0.0, 0.0
        top = self.sagittal_body.chain.links[-1]
        self._chest_lever = self._lever_row(self.sagittal_body.chain,
                                            cfg.chest_fraction * top.length)
        ftop = frontal_chain.links[-1]
        self._chest_lever_f = self._lever_row(frontal_chain, cfg.chest_fraction * ftop.length)
        self._build_tables()

    @staticmethod
    def _lever_row(chain: SerialChain, distance_on_top: float) -> np.ndarray:
        """Row ``r`` with ``x_point = -r . phi`` for a point on the top link (linear)."""
        r = chain.lengths.copy()
        r[-1] = distance_on_top
        return r @ chain.T

    # ------------------------------------------------------------------ condition
    def set_condition(self, toi: int, exo_on: bool) -> None:
        """Switch to another TOI's controller and exoskeleton setting, keeping the body state.

        The dry-run rig calls this when the VR scene and the exoskeleton mode change, so the
        simulated subject behaves like a person under the new condition.
        """
        with self._lock:
            self._set_condition(toi, exo_on)

    def _set_condition(self, toi: int, exo_on: bool) -> None:
        cfg = self.config
        if cfg.controller is not None:
            params = cfg.controller
        elif cfg.gait == "stance":
            params = TABLE6_STANCE.get(toi, TABLE6_STANCE[1])
        else:
            params = KNEELING_CONTROLLERS.get(toi, KNEELING_CONTROLLERS[1])
        design_exo = self.exo_law if (exo_on and cfg.subject_adapts) else None
        state = self.sagittal.x.copy()
        self.sagittal = _PlaneModel(self.sagittal_body, paper_R(params.alpha, params.beta),
                                    design_exo, cfg.dt_s)
        self.sagittal.x[:] = state
        self.params = params
        self._sigma = np.asarray(params.sigma, dtype=float) * cfg.noise_scale_nm
        self._sigma_all = np.concatenate([self._sigma, self._sigma_frontal])
        cfg.toi, cfg.exo_on = toi, exo_on
        self._build_tables()

    # ------------------------------------------------------------------ events
    def step_off(self) -> None:
        """The subject steps off the plate: no load until :meth:`step_on`."""
        self.loaded = False

    def step_on(self) -> None:
        """The subject steps back on, upright and at rest."""
        with self._lock:
            self.loaded = True
            self.sagittal.x = np.zeros_like(self.sagittal.x)
            self.frontal.x = np.zeros_like(self.frontal.x)

    def set_exo_torque(self, total_nm: float) -> None:
        """Torque on the knee from the exoskeleton (both legs together) [N m]."""
        self.exo_torque_nm = float(total_nm) if np.isfinite(total_nm) else 0.0

    @property
    def knee_state(self) -> tuple[float, float]:
        """Knee angle [rad] and velocity [rad/s] now."""
        if self.knee_index is None:
            return 0.0, 0.0
        n = self.sagittal.n
        return float(self.sagittal.x[self.knee_index]), float(self.sagittal.x[n + self.knee_index])

    # ------------------------------------------------------------------ stepping
    def _build_tables(self) -> None:
        """(Re)build the stacked block model (after a controller change)."""
        cfg = self.config
        g = self.sagittal.g
        fz_dyn = self.sagittal.mass * g
        self._tables = _BlockTables(
            self.sagittal, self.frontal, knee_index=self.knee_index,
            chest_lever=self._chest_lever, chest_lever_f=self._chest_lever_f,
            fz_dyn=fz_dyn, fz=fz_dyn + self.static_mass * g,
            cop_x_const=cfg.ankle_x_m + (self.static_mass * g * self.static_x
                                         - self.static_mass * g * cfg.ankle_x_m)
            / (fz_dyn + self.static_mass * g),
            max_segment=min(self._hold_steps, _MAX_SEGMENT))

    def advance(self, steps: int) -> SubjectFrame:
        """Advance ``steps`` internal steps and return their outputs.

        The noise is held for ``noise_hold_s`` and the external exo torque is constant within
        a call, so the block splits into segments of constant input; each segment's outputs
        come from one product with the precomputed powers of :class:`_BlockTables` (the
        state-dependent ``internal_exo`` law is applied step by step instead).
        """
        with self._lock:
            return self._advance(int(steps))

    def _advance(self, steps: int) -> SubjectFrame:
        if steps < 0:
            raise ValueError(f"steps must be >= 0, got {steps}")
        cfg = self.config
        tab = self._tables
        sag, fro = self.sagittal, self.frontal
        n, N, nf = tab.n, tab.N, tab.nf
        dt_ns = self.dt_ns
        t = np.arange(self.t_ns, self.t_ns + dt_ns * steps, dt_ns, dtype=np.int64) \
            if dt_ns > 0 else np.full(steps, self.t_ns, dtype=np.int64)
        hold = self._hold_steps
        c0 = self._step_count
        # one draw per hold boundary in [c0, c0 + steps): the same stream as one call each
        first = -(-c0 // hold) * hold
        if first < c0 + steps:
            draws = self.rng.standard_normal(((c0 + steps - 1 - first) // hold + 1, n + nf))
            draws *= self._sigma_all
        knee = self.knee_index
        internal = knee is not None and cfg.internal_exo and cfg.exo_on
        external = knee is not None and not internal
        z = tab.z  # [state; input; 1]
        z[: 2 * n] = sag.x  # (always copied in: the state may have been set from outside)
        z[2 * n : N] = fro.x
        v = tab.v  # view of the input: [sagittal joint input; frontal noise]
        P = _N_OUTPUTS
        pieces = []
        pos = drawn = 0
        while pos < steps:
            phase = (c0 + pos) % hold
            if phase == 0:
                self._v = draws[drawn]
                drawn += 1
            end = min(steps, pos + hold - phase, pos + tab.max_segment)
            length = end - pos
            v[:] = self._v
            if internal:
                law, fused, u, w = self.exo_law, tab.fused[1], v[:n], self._v[:n]
                for _ in range(length):
                    u[:] = w + law.joint_torques(z[:n], z[n : 2 * n])
                    r = fused @ z
                    pieces.append(r[:P])
                    z[:N] = r[P:]
            else:
                if external:
                    v[knee] += self.exo_torque_nm
                if length < len(tab.fused):  # outputs and the next state in one product
                    r = tab.fused[length] @ z
                    pieces.append(r[: length * P])
                    z[:N] = r[length * P :]
                else:
                    pieces.append((tab.y[:length] @ z).reshape(-1))
                    z[:N] = tab.f[length] @ z
            pos = end
        # publish the new state as new arrays (readers holding the old ones see a snapshot)
        state = z[:N].copy()
        self.sagittal.x, self.frontal.x = state[: 2 * n], state[2 * n :]
        self._step_count = c0 + steps
        self.t_ns = int(t[-1] + self.dt_ns) if steps else self.t_ns
        flat = pieces[0] if len(pieces) == 1 else np.concatenate(pieces) if pieces \
            else np.empty(0)
        rows = flat.reshape(steps, P).T  # one strided view per output
        if not self.loaded:
            rows[:_N_PLATE_OUTPUTS] = 0.0
        return SubjectFrame(t, *rows, loaded=self.loaded)


class _BlockTables:
    """Both planes stacked into one block-diagonal LTI system, with precomputed powers.

    State ``s = [x_sag (2n); x_fro (2 nf)]`` (``N``), input ``v = [u_sag (n); w_fro (nf); 1]``
    (``M``; ``u_sag`` = noise + exo torque on the knee, the constant 1 carries the affine
    offsets). Per step ``y_k = C s_k + D v_k`` (the twelve :data:`_OUTPUT_KEYS` of the state
    *before* the step and its derivative) and ``s_{k+1} = Phi s_k + Gamma v_k``. While ``v``
    is held for ``L`` steps, ``s_k = Phi^k s_0 + G_k v`` with ``G_k = sum_{j<k} Phi^j Gamma``,
    so ``y_k = y[k] @ [s_0; v]`` with ``y[k] = [C Phi^k | C G_k + D]`` for ``k < L`` and
    ``s_L = f[L] @ [s_0; v]`` with ``f[L] = [Phi^L | G_L]``.
    """

    def __init__(self, sag: _PlaneModel, fro: _PlaneModel, *, knee_index: int | None,
                 chest_lever: np.ndarray, chest_lever_f: np.ndarray, fz_dyn: float,
                 fz: float, cop_x_const: float, max_segment: int) -> None:
        n, nf = sag.n, fro.n
        N = 2 * n + 2 * nf
        M = n + nf + 1
        self.n, self.nf, self.N, self.K = n, nf, N, N + M
        self.max_segment = max_segment = max(1, int(max_segment))
        S, F = slice(0, 2 * n), slice(2 * n, N)  # state blocks
        us, uf, one = slice(0, n), slice(n, n + nf), n + nf  # input blocks
        phi = np.zeros((N, N))
        phi[S, S], phi[F, F] = sag.phi, fro.phi
        gamma = np.zeros((N, M))
        gamma[S, us], gamma[F, uf] = sag.gamma, fro.gamma
        C = np.zeros((_N_OUTPUTS, N))
        D = np.zeros((_N_OUTPUTS, M))
        # grf = -(h'T q''): the row times xdot = A_cl x + B u
        C[0, S], D[0, us] = -(sag.row @ sag.A_cl), -(sag.row @ sag.B)
        C[1, F], D[1, uf] = -(fro.row @ fro.A_cl), -(fro.row @ fro.B)
        D[2, one] = fz
        # COP from the base torque u_1 - K_1 x over the vertical force
        C[3, S], D[3, 0], D[3, one] = -sag.K[0] / fz, 1.0 / fz, cop_x_const
        scale_f = fz_dyn / fz / fz_dyn
        C[4, F], D[4, n] = -fro.K[0] * scale_f, scale_f
        # chest acceleration: lever times the joint accelerations (second half of xdot)
        C[5, S] = -(chest_lever @ sag.A_cl[n:])
        D[5, us] = -(chest_lever @ sag.B[n:])
        C[6, F] = -(chest_lever_f @ fro.A_cl[nf:])
        D[6, uf] = -(chest_lever_f @ fro.B[nf:])
        C[8, :n] = 1.0
        C[9, 2 * n : 2 * n + nf] = 1.0
        if knee_index is not None:
            C[10, knee_index] = 1.0
            C[11, n + knee_index] = 1.0
        y = np.empty((max_segment, _N_OUTPUTS, N + M))
        f = np.empty((max_segment + 1, N, N + M))
        power, drive = np.eye(N), np.zeros((N, M))
        for k in range(max_segment + 1):
            f[k, :, :N], f[k, :, N:] = power, drive
            if k < max_segment:
                y[k, :, :N], y[k, :, N:] = C @ power, C @ drive + D
            power, drive = phi @ power, phi @ drive + gamma
        self.y, self.f = y, f
        # fused[L] = [y[0]; ...; y[L-1]; f[L]]: a short segment's outputs and end state at once
        self.fused = [np.empty((0, N + M))] + [
            np.vstack([y[:L].reshape(L * _N_OUTPUTS, N + M), f[L]])
            for L in range(1, min(max_segment, _MAX_FUSED) + 1)]
        self.z = np.zeros(N + M)  # work vector [state; input; 1]
        self.z[-1] = 1.0
        self.v = self.z[N : N + n + nf]
