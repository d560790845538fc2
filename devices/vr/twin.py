"""Headless VR scene peer: the contract of :mod:`scenes_spec.vr` with a simulated welder.

Threads
-------
- one *frame loop* at ``rate_hz`` (60-90 Hz): steps the welder, deposits ink, publishes
  ``weld_gun`` / ``ink`` (welding scene only) and the 1 Hz ``scene_state``;
- one worker per command queryable (:class:`devices.zenoh_util.JsonQueryable`): Zenoh
  callbacks only enqueue. Scene, welder and counters are guarded by one lock, which is
  never held while publishing.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np
import zenoh

from devices import zenoh_util
from devices.core import Clock, FaultPlan, Twin
from devices.vr.scene import APP_VERSION, SceneModel
from devices.vr.welder import SimulatedWelder, SwayLevel, WelderConfig
from scenes_spec import keys, vr
from scenes_spec.workpieces import DEFAULT_WORKPIECE

log = logging.getLogger(__name__)


class VRSceneTwin(Twin):
    """A simulated VR scene speaking the Zenoh contract.

    Parameters
    ----------
    name : str
        Device name (logging only; the wire device is always ``vr``).
    port : int
        Listen port on ``host`` (the driver connects here).
    host : str
        Listen address.
    rig : str
        Rig segment of the keys.
    rate_hz : float
        Frame rate of ``weld_gun`` [Hz] (60-90 per the contract).
    workpiece, scene, elevation : str
        Initial state (contract: ``butt_straight``, ``balance``, ``LE``).
    welder : WelderConfig, optional
        Simulated welder parameters (seeded).
    sway_level : callable, optional
        ``sway_level() -> float`` postural sway [m] that scales the hand error.
    ack_delay_s : float
        Extra delay before every command reply [s] (to test timeouts).
    validate_outgoing : bool
        Check every published message against its schema (counts ``outgoing_errors``).
    connect : list of str, optional
        Extra endpoints to connect to (e.g. a lab router).
    zenoh_options : dict, optional
        More :func:`devices.zenoh_util.session_config` arguments (``tls``, ``lease_ms``...).
    faults : FaultPlan, optional
        ``dropout_prob`` drops ``weld_gun`` messages (their counters are skipped).
    """

    family = "vr"

    def __init__(self, name: str = "vr", *, port: int = vr.DEFAULT_PORT,
                 host: str = zenoh_util.LOOPBACK, rig: str = keys.DEFAULT_RIG,
                 rate_hz: float = 72.0, workpiece: str = DEFAULT_WORKPIECE,
                 scene: str = "balance", elevation: str = "LE",
                 welder: WelderConfig | None = None, sway_level: SwayLevel | None = None,
                 ack_delay_s: float = 0.0, validate_outgoing: bool = False,
                 connect: list[str] | None = None, zenoh_options: dict[str, Any] | None = None,
                 clock: Clock | None = None, faults: FaultPlan | None = None,
                 app_version: str = APP_VERSION) -> None:
        super().__init__(name, clock=clock, faults=faults)
        if rate_hz <= 0:
            raise ValueError("rate_hz must be positive")
        self.port, self.host, self.rig = int(port), host, rig
        self.rate_hz = float(rate_hz)
        self.ack_delay_s = float(ack_delay_s)
        self.validate_outgoing = validate_outgoing
        self._connect = list(connect or [])
        self._zenoh_options = dict(zenoh_options or {})
        self._initial = {"workpiece": workpiece, "scene": scene, "elevation": elevation,
                         "app_version": app_version}
        self.scene = SceneModel(**self._initial)
        self.welder = SimulatedWelder(welder or WelderConfig(), sway_level)
        self._trial_pending = True
        self._rng = np.random.default_rng(self.faults.seed)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._session: zenoh.Session | None = None
        self._queryables: list[zenoh_util.JsonQueryable] = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._token: zenoh.LivelinessToken | None = None
        self.counters = dict.fromkeys(vr.STREAMS, 0)
        self.published = dict.fromkeys(vr.STREAMS, 0)
        self.outgoing_errors: list[str] = []
        self.commands_handled = 0

    # ------------------------------------------------------------------ life cycle
    @property
    def address(self) -> str:
        return zenoh_util.endpoint(self.port, self.host)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        """Open the session, declare queryables, publishers and the token; start the loop."""
        if self.running:
            return
        self._stop.clear()
        with self._lock:  # a (re)started scene app begins fresh: initial state, counters at 0
            self.scene = SceneModel(**self._initial)
            self._trial_pending = True
            self.welder.abort()
            self.counters = dict.fromkeys(vr.STREAMS, 0)
        self._session = zenoh_util.open_session(listen=[self.address], connect=self._connect,
                                                **self._zenoh_options)
        s = self._session
        drop, block = zenoh.CongestionControl.DROP, zenoh.CongestionControl.BLOCK
        for stream, cc in (("weld_gun", drop), ("ink", block), ("scene_state", block)):
            self._publishers[stream] = s.declare_publisher(
                vr.stream_key(stream, self.rig), encoding=zenoh_util.JSON,
                congestion_control=cc, express=stream == "weld_gun")
        for command in vr.COMMANDS:
            self._queryables.append(zenoh_util.JsonQueryable(
                s, vr.command_key(command, self.rig),
                lambda req, c=command: self._on_command(c, req),
                on_error=lambda msg, c=command: self._on_bad_request(c, msg)))
        self._token = s.liveliness().declare_token(vr.liveliness_key(self.rig))
        self._publish_state("startup")  # peers not yet connected get the 1 Hz messages
        self._thread = threading.Thread(target=self._loop, name=f"{self.name}-frames",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Undeclare the token first (presence goes), then everything else (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        for q in self._queryables:
            q.close()
        self._queryables.clear()
        for pub in self._publishers.values():
            pub.undeclare()
        self._publishers.clear()
        if self._session is not None:
            self._session.close()
            self._session = None

    # ------------------------------------------------------------------ commands
    def _on_command(self, command: str, request: Any) -> dict[str, Any]:
        if self.ack_delay_s > 0:
            time.sleep(self.ack_delay_s)  # worker thread, never a Zenoh callback
        with self._lock:
            reply, changed = self.scene.handle(command, request, self.clock.now_ns())
            if reply["ok"]:
                self._after_command(command)
            self.commands_handled += 1
        if changed:
            self._publish_state("change")
        self._check("vr_reply", reply)
        return reply

    def _on_bad_request(self, command: str, message: str) -> dict[str, Any]:
        with self._lock:
            return self.scene.error_reply(command, message, self.clock.now_ns())

    def _after_command(self, command: str) -> None:
        state = self.scene.state
        if command == "set_workpiece":
            self.welder.abort()
            self._trial_pending = True
        elif command == "set_elevation":
            self.welder.set_elevation(state.elevation)
        elif command == "set_scene" and state.scene != "welding":
            self.welder.abort()
        if state.scene == "welding" and self._trial_pending:
            self._trial_pending = False
            self.welder.start_trial(self.scene.workpiece, state.elevation)

    # ------------------------------------------------------------------ publishing
    def _check(self, schema: str, payload: dict[str, Any]) -> None:
        if self.validate_outgoing:
            problems = vr.message_errors(schema, payload)
            if problems:
                self.outgoing_errors.append(f"{schema}: {'; '.join(problems)}")

    def _put(self, stream: str, payload: dict[str, Any]) -> None:
        pub = self._publishers.get(stream)
        if pub is None:
            return
        self._check(vr.STREAM_SCHEMAS[stream], payload)
        try:
            pub.put(zenoh_util.to_json_bytes(payload))
            self.published[stream] += 1
        except zenoh.ZError as exc:  # session closing under us
            log.debug("%s: put %s failed: %s", self.name, stream, exc)

    def _next_counter(self, stream: str) -> int:
        value = self.counters[stream]
        self.counters[stream] = value + 1
        return value

    def _publish_state(self, reason: str) -> None:
        with self._lock:
            msg = vr.SceneStateMessage(self._next_counter("scene_state"), self.clock.now_ns(),
                                       reason, self.scene.state).to_dict()
        self._put("scene_state", msg)

    def _frame(self, now_ns: int, dt_s: float) -> list[tuple[str, dict[str, Any]]]:
        """One scene frame under the lock: welder step, contact, ink (welding scene only)."""
        if self.scene.state.scene != "welding":
            return []
        pose = self.welder.step(dt_s)
        u, v, n = pose.position_m
        contact = self.scene.contact(u, v, n)
        gun_counter = self._next_counter("weld_gun")
        wp_id = self.scene.state.workpiece
        out: list[tuple[str, dict[str, Any]]] = []
        if not (self.faults.dropout_prob and self._rng.random() < self.faults.dropout_prob):
            out.append(("weld_gun", vr.WeldGunMessage(
                gun_counter, now_ns, wp_id, pose.position_m, pose.orientation_wxyz,
                pose.trigger, contact).to_dict()))
        if pose.trigger and contact:
            seg = self.scene.deposit(u, v)
            out.append(("ink", {"counter": self._next_counter("ink"), "device_time_ns": now_ns,
                                "gun_counter": gun_counter, **seg}))
        else:
            self.scene.lift()
        return out

    def _loop(self) -> None:
        period_ns = int(round(1e9 / self.rate_hz))
        next_ns = self.clock.now_ns()
        last_ns: int | None = None
        next_state_ns = next_ns + int(vr.SCENE_STATE_PERIOD_S * 1e9)
        while not self._stop.is_set():
            now = self.clock.now_ns()
            dt = (now - last_ns) / 1e9 if last_ns is not None else 1.0 / self.rate_hz
            last_ns = now
            try:
                with self._lock:
                    messages = self._frame(now, dt)
                for stream, payload in messages:
                    self._put(stream, payload)
                if now >= next_state_ns:
                    next_state_ns += int(vr.SCENE_STATE_PERIOD_S * 1e9)
                    self._publish_state("periodic")
            except Exception:  # keep the scene alive; a real app would log and continue
                log.exception("%s: frame failed", self.name)
            next_ns += period_ns
            if next_ns < now - period_ns:  # fell behind (suspended): resynchronise
                next_ns = now
            self.clock.sleep_until(next_ns)
