"""The vectorised SimulatedSubject.advance against the original per-step loop (kept here)."""

from __future__ import annotations

import sys
import threading
import time

import numpy as np
import pytest

from devices.subject import SimulatedSubject, SubjectConfig, SubjectFrame

KEYS = ("grf_x", "grf_y", "grf_z", "cop_x", "cop_y", "chest_acc_x", "chest_acc_y",
        "chest_acc_z", "trunk_pitch", "trunk_roll", "knee_angle", "knee_velocity")


class ReferenceSubject(SimulatedSubject):
    """The subject with the original, straightforward per-step ``advance`` (the reference)."""

    def __init__(self, config: SubjectConfig | None = None, *, start_ns: int = 0) -> None:
        super().__init__(config, start_ns=start_ns)
        self._w = np.zeros(self.sagittal.n)
        self._wf = np.zeros(2)

    def advance(self, steps: int) -> SubjectFrame:
        cfg = self.config
        sag, fro = self.sagittal, self.frontal
        n = sag.n
        out = {k: np.empty(steps) for k in KEYS}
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


def _pair(**config: object) -> tuple[SimulatedSubject, ReferenceSubject]:
    start = 1_700_000_000_000_000_000
    return (SimulatedSubject(SubjectConfig(**config), start_ns=start),  # type: ignore[arg-type]
            ReferenceSubject(SubjectConfig(**config), start_ns=start))  # type: ignore[arg-type]


def _concat(frames: list[SubjectFrame]) -> dict[str, np.ndarray]:
    out = {key: np.concatenate([getattr(f, key) for f in frames]) for key in KEYS}
    out["t_ns"] = np.concatenate([f.t_ns for f in frames])
    return out


def _assert_same(fast: list[SubjectFrame], ref: list[SubjectFrame]) -> None:
    assert [f.loaded for f in fast] == [f.loaded for f in ref]
    assert [len(f.t_ns) for f in fast] == [len(f.t_ns) for f in ref]
    a, b = _concat(fast), _concat(ref)
    np.testing.assert_array_equal(a["t_ns"], b["t_ns"])
    for key in KEYS:
        scale = float(np.max(np.abs(b[key]))) if b[key].size else 0.0
        np.testing.assert_allclose(a[key], b[key], rtol=1e-9, atol=1e-9 * scale + 1e-300,
                                   err_msg=key)


def _drive(fast: SimulatedSubject, ref: ReferenceSubject, script: list) -> None:
    """Run the same script of calls on both subjects and compare every output."""
    out_fast: list[SubjectFrame] = []
    out_ref: list[SubjectFrame] = []
    for item in script:
        if isinstance(item, int):
            out_fast.append(fast.advance(item))
            out_ref.append(ref.advance(item))
            continue
        name, *args = item
        getattr(fast, name)(*args)
        getattr(ref, name)(*args)
    _assert_same(out_fast, out_ref)
    assert fast.t_ns == ref.t_ns and fast._step_count == ref._step_count
    np.testing.assert_allclose(fast.sagittal.x, ref.sagittal.x, rtol=1e-9,
                               atol=1e-9 * float(np.max(np.abs(ref.sagittal.x))))
    np.testing.assert_allclose(fast.frontal.x, ref.frontal.x, rtol=1e-9,
                               atol=1e-9 * float(np.max(np.abs(ref.frontal.x))))
    assert fast.knee_state == pytest.approx(ref.knee_state, rel=1e-9, abs=1e-12)


SCRIPT = [
    1, 1, 3, 10, ("set_exo_torque", 12.5), 10, 7, 13, ("set_exo_torque", -30.0), 100, 0,
    ("set_exo_torque", float("nan")), 25, ("step_off",), 10, 33, ("step_on",), 4, 250,
    ("set_condition", 4, True), ("set_exo_torque", 40.0), 17, 10, 10, 1,
    ("set_condition", 2, False), 9, 101, ("set_exo_torque", 0.0), 1000, 5,
]


@pytest.mark.parametrize("gait", ["stance", "kneeling"])
@pytest.mark.parametrize("exo_on", [False, True])
@pytest.mark.parametrize("internal_exo", [False, True])
def test_advance_matches_the_per_step_reference(gait: str, exo_on: bool,
                                                internal_exo: bool) -> None:
    fast, ref = _pair(gait=gait, exo_on=exo_on, internal_exo=internal_exo, seed=7)
    _drive(fast, ref, SCRIPT)


@pytest.mark.parametrize("noise_hold_s", [0.001, 0.003, 0.25])
def test_other_noise_holds_and_long_segments(noise_hold_s: float) -> None:
    # 0.25 s = 250 steps: longer than the precomputed segment table, so segments split
    fast, ref = _pair(gait="kneeling", exo_on=True, seed=3, noise_hold_s=noise_hold_s,
                      subject_adapts=True)
    _drive(fast, ref, [5, 240, ("set_exo_torque", 3.0), 260, 1, 499, ("step_off",), 2,
                       ("set_condition", 8, True), 777])


def test_internal_exo_with_the_clamp_active() -> None:
    # large noise drives the stiffness law into its 35 N m clamp: the step-by-step path
    fast, ref = _pair(gait="stance", exo_on=True, internal_exo=True, seed=11,
                      noise_scale_nm=60.0)
    _drive(fast, ref, [50, 10, 1, 200])
    law = fast.exo_law
    q = np.array([0.0, 1.0, 0.0])
    assert law.per_leg_torque(q, q) == pytest.approx(-law.limit)  # the clamp exists


def test_frame_layout_and_empty_block() -> None:
    subject = SimulatedSubject(SubjectConfig(seed=1), start_ns=5_000)
    empty = subject.advance(0)
    assert empty.t_ns.size == 0 and empty.grf_x.size == 0 and subject.t_ns == 5_000
    frame = subject.advance(12)
    np.testing.assert_array_equal(frame.t_ns, 5_000 + 1_000_000 * np.arange(12))
    assert subject.t_ns == 5_000 + 12 * 1_000_000
    for key in KEYS:
        assert getattr(frame, key).shape == (12,)
    assert np.all(frame.grf_z > 600) and np.all(frame.chest_acc_z == 0.0)
    with pytest.raises(ValueError):
        subject.advance(-1)


def _us_per_step(subject: SimulatedSubject, block: int, steps: int = 2000) -> float:
    calls = max(1, steps // block)
    best = float("inf")
    for _ in range(3):
        begin = time.perf_counter()
        for i in range(calls):
            subject.set_exo_torque(0.5 * (i % 5))
            subject.advance(block)
        best = min(best, (time.perf_counter() - begin) / (calls * block))
    return best * 1e6


def test_blocks_of_ten_are_much_faster_than_the_reference() -> None:
    fast, ref = _pair(gait="stance", exo_on=True, seed=2)
    t_fast = _us_per_step(fast, 10)
    t_ref = _us_per_step(ref, 10)
    # measured about 15x on a loaded 2-core box; a generous floor against timing noise
    assert t_fast * 4 < t_ref, (t_fast, t_ref)


def test_two_threads_advancing_one_subject_serialise() -> None:
    shared = SimulatedSubject(SubjectConfig(seed=4))
    alone = SimulatedSubject(SubjectConfig(seed=4))
    start = threading.Barrier(2)

    def run(block: int) -> None:
        start.wait()
        for _ in range(300):
            shared.advance(block)

    threads = [threading.Thread(target=run, args=(b,)) for b in (10, 3)]
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads often: without the lock this fails
    try:
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    finally:
        sys.setswitchinterval(interval)
    alone.advance(300 * 13)  # the trajectory does not depend on how the steps are split
    assert shared._step_count == alone._step_count == 3900
    assert shared.t_ns == alone.t_ns
    np.testing.assert_allclose(shared.sagittal.x, alone.sagittal.x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(shared.frontal.x, alone.frontal.x, rtol=1e-9, atol=1e-12)
