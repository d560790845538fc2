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
"""

from __future__ import annotations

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
    """Outputs of one block of steps; arrays of shape (steps,)."""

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
        """Advance one step with joint input ``u`` (noise + external torque); return (x, xdot)."""
        x = self.x
        xdot = self.A_cl @ x + self.B @ u
        self.x = self.phi @ x + self.gamma @ u
        return x, xdot


class SimulatedSubject:
    """A subject standing or kneeling on the plate, swaying in two planes (thread-unsafe)."""

    def __init__(self, config: SubjectConfig | None = None, *, start_ns: int = 0) -> None:
        self.config = cfg = config or SubjectConfig()
        self.rng = np.random.default_rng(cfg.seed)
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
        self._w = np.zeros(self.sagittal.n)
        self._wf = np.zeros(2)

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
        cfg.toi, cfg.exo_on = toi, exo_on

    # ------------------------------------------------------------------ events
    def step_off(self) -> None:
        """The subject steps off the plate: no load until :meth:`step_on`."""
        self.loaded = False

    def step_on(self) -> None:
        self.loaded = True
        self.sagittal.x[:] = 0.0
        self.frontal.x[:] = 0.0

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
    def advance(self, steps: int) -> SubjectFrame:
        """Advance ``steps`` internal steps and return their outputs."""
        cfg = self.config
        sag, fro = self.sagittal, self.frontal
        n = sag.n
        out = {k: np.empty(steps) for k in (
            "grf_x", "grf_y", "grf_z", "cop_x", "cop_y", "chest_acc_x", "chest_acc_y",
            "chest_acc_z", "trunk_pitch", "trunk_roll", "knee_angle", "knee_velocity")}
        t = self.t_ns + self.dt_ns * np.arange(steps, dtype=np.int64)
        g = sag.g
        for i in range(steps):
            if self._step_count % self._hold_steps == 0:
                self._w = self.rng.standard_normal(n) * self._sigma
                self._wf = self.rng.standard_normal(2) * self._sigma_frontal
            self._step_count += 1
            u = self._w.copy()
            if self.knee_index is not None:
                if cfg.internal_exo and cfg.exo_on:
                    q, qd = sag.x[:n], sag.x[n:]
                    u += self.exo_law.joint_torques(q, qd)
                else:
                    u[self.knee_index] += self.exo_torque_nm
            x, xdot = sag.step(u)
            xf, xfdot = fro.step(self._wf.copy())
            # sagittal: -Fx = h'T q''; base torque = u_1 - K_1 x (human + device at the base)
            minus_fx = sag.row @ xdot
            tau_base = u[0] - sag.K[0] @ x
            fz_dyn = sag.mass * g
            minus_fy = fro.row @ xfdot
            tau_base_f = self._wf[0] - fro.K[0] @ xf
            fz = fz_dyn + self.static_mass * g
            cop_dyn = tau_base / fz_dyn
            out["grf_x"][i] = -minus_fx
            out["grf_y"][i] = -minus_fy
            out["grf_z"][i] = fz
            out["cop_x"][i] = cfg.ankle_x_m + (fz_dyn * cop_dyn
                                               + self.static_mass * g * self.static_x
                                               - self.static_mass * g * cfg.ankle_x_m) / fz
            out["cop_y"][i] = tau_base_f / fz_dyn * (fz_dyn / fz)
            out["chest_acc_x"][i] = -(self._chest_lever @ xdot[n:])
            out["chest_acc_y"][i] = -(self._chest_lever_f @ xfdot[2:])
            out["chest_acc_z"][i] = 0.0
            out["trunk_pitch"][i] = float(np.sum(x[:n]))
            out["trunk_roll"][i] = float(np.sum(xf[:2]))
            if self.knee_index is not None:
                out["knee_angle"][i] = x[self.knee_index]
                out["knee_velocity"][i] = x[n + self.knee_index]
            else:
                out["knee_angle"][i] = out["knee_velocity"][i] = 0.0
        self.t_ns = int(t[-1] + self.dt_ns) if steps else self.t_ns
        if not self.loaded:
            for key in ("grf_x", "grf_y", "grf_z", "cop_x", "cop_y"):
                out[key][:] = 0.0
        return SubjectFrame(t_ns=t, loaded=self.loaded, **out)
