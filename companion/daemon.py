"""The companion daemon: links, relay, setpoint interception, safety tick, telemetry, systemd.

Data flows one way: link -> frame -> (signing check) -> relay -> (intercept -> policy -> control
core -> filter -> pack -> sign) -> vehicle link. Every frame of a ground station that the router would
deliver to the vehicle is looked up in the policy table (`companion.control.gcs_policy`, fail closed): relayed
unchanged, filtered, or refused. The vehicle's frames, and frames routed only between ground stations,
are relayed unchanged by the routing rules of `router`. Telemetry from the vehicle feeds the state
intake on the way through (it is still relayed); the autopilot's HEARTBEAT says whether it is armed.

MAVLink 2 signing is optional per endpoint (config `signing`; rules in `companion.link.signing`): a frame
refused by its endpoint's signing never reaches the intercept, so nothing unsigned or wrongly signed
on a signed link can move the vehicle; the daemon's own frames are signed for every endpoint with a key.

A command the daemon refuses is answered with COMMAND_ACK DENIED *in the name of the component it
was addressed to* (the autopilot, usually), not from 191: the daemon consumed the command, so that
component never sees it, and MAVSDK and QGroundControl accept an ack only from the component they
sent the command to (an ack from 191 is ignored and the GCS retries until it times out). The
STATUSTEXT that goes with the refusal comes from 191 and says who refused.

Decisions run off the event loop. A setpoint is checked and stored on the loop (`ControlCore.accept`;
one older than control.setpoint_timeout_s when the loop takes it is dropped and counted, never
executed) and the safety tick decides at once: `ControlCore.tick`, the filter with it, runs on one
control thread, and the loop waits for it at most the filter's time budget (filter.time_budget_s, plus
a few ms for the hand-off). A decision that has not come by then is dropped when it comes; the vehicle
gets u = -k v, counted (decision_overruns) and logged. So relaying, heartbeats and the tick itself
never wait on the filter.

The companion's HEARTBEAT reaches the ground stations only right after an autopilot HEARTBEAT has
been relayed to them, never while the autopilot is silent, so every GCS hears the autopilot first.
MAVSDK takes a system as connected on its first HEARTBEAT from any component and learns that it is
PX4 only from the autopilot's: with the companion's first, `first_autopilot()` returned a system of
unknown autopilot and MAVSDK took its generic paths (action take-off with an AMSL altitude that PX4
refused as "Already higher than takeoff altitude", no MIS_TAKEOFF_ALT).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import gc
import inspect
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import structlog
from pymavlink.dialects.v20 import common as mavlink

from filter import STATUS_OVER_BUDGET, EllipsoidSet, SafetyFilter

from companion.config import DaemonConfig
from companion.control import telemetry
from companion.control.autopilot_setup import Limits, SetupCheck
from companion.control.consistent_velocity import ConsistentVelocity
from companion.control.core import Command, ControlCore, ControlGains, state_predictor
from companion.control.estimate_guard import EstimateGuard
from companion.control.gcs_policy import Action, Context, undecoded_verdict, verdict
from companion.control.global_frame import GlobalReference, local_from_global
from companion.control.model_watch import TEXT as MODEL_WATCH_TEXT
from companion.control.model_watch import ModelWatch
from companion.control.refusals import refusal_answer
from companion.control.safety_state import SafetyStateMachine
from companion.control.setpoints import acceleration_setpoint
from companion.control.speed_governor import SpeedGovernor
from companion.control.state_intake import StateIntake
from companion.control.unseen_space import OUTSIDE, UnseenSpace
from companion.link.endpoints import endpoint_for
from companion.link.frames import _default_dialect as frame_dialect
from companion.link.router import Relay, destinations
from companion.link.signing import LinkSigning, SigningClock, StreamTable, strip_signature
from companion.link.tlog import TlogWriter
from companion.perception.pipeline import Perception, no_depth_report
from companion.service import sdnotify
from companion.service.status_file import write_status
from companion.service.threads import on_daemon_thread
from companion.service.throttle import Throttle
from companion.service.timeouts import wait_for

log = structlog.get_logger("safer_splat")

VEHICLE = "vehicle"
_STATE_MESSAGES = ("ODOMETRY", "LOCAL_POSITION_NED", "ATTITUDE")
_GLOBAL_REFERENCE_MESSAGES = ("GPS_GLOBAL_ORIGIN", "HOME_POSITION")
#: Messages that carry the autopilot's time_boot_ms (a reboot sets it back: companion.control.autopilot_setup).
_BOOT_CLOCK_MESSAGES = ("ATTITUDE", "SYSTEM_TIME")
#: How often the daemon asks the vehicle for GPS_GLOBAL_ORIGIN and HOME_POSITION: while unknown, once known.
GLOBAL_REFERENCE_REQUEST_S = (2.0, 10.0)
_THROTTLE_PERIOD_S = 1.0
COUNTERS_LOG_PERIOD_S = 10.0
SHUTDOWN_TASKS_S = 10.0  # the daemon's tasks must end this soon after stop
SHUTDOWN_MAPPING_S = 30.0  # stopping the mapping worker (it saves the map first) must end this soon
TASK_RESTART_S = 0.1  # a daemon task that raised is restarted after this (logged and counted)
DECISION_HANDOFF_S = 0.005  # the control thread's hand-off, on top of the filter's time budget
# How long a thread holds the interpreter before another that waits for it gets it, s. At CPython's
# 5 ms default each hand-off of a decision (loop -> control thread -> loop) can wait 5 ms on a thread
# that decodes frames or relays: in the online loopback (vehicle, renderer and daemon in one process on
# 2 cores) 18 % of the decisions overran the budget in a run at 5 ms, 3-12 % in five runs at 1 ms.
GIL_SWITCH_INTERVAL_S = 0.001
# The loop watch (Daemon._watch_loop) arms a timer of LOOP_PROBE_S and measures how late it fires: for
# that long the loop ran something else. A block of B s shows as B - LOOP_PROBE_S .. B late.
LOOP_PROBE_S = 0.005
LOOP_BLOCK_S = 0.015  # a timer this late: the loop may have been blocked for LOOP_BLOCK_S + LOOP_PROBE_S (20 ms)


@dataclass
class DaemonCounters:
    setpoints_filtered: int = 0
    setpoints_modified: int = 0  # commands sent that differ from the pilot's demand
    stale_setpoints: int = 0  # setpoints dropped: older than control.setpoint_timeout_s when taken
    decision_overruns: int = 0  # ticks that braked: no decision within the budget, or it failed
    filter_too_slow: int = 0  # commands that braked: the filter step ran over filter.time_budget_s
    recoveries: int = 0  # commands that brought the vehicle back through a surface it had crossed (filter)
    loop_late_max_ms: float = 0.0  # the latest the loop watch's timer fired (LOOP_PROBE_S), ms
    loop_blocks: int = 0  # loop watch timers that fired LOOP_BLOCK_S late or later
    refused: dict = field(default_factory=dict)
    commands_sent: int = 0
    state_messages: int = 0
    transitions: int = 0
    shutdown_steps_failed: dict = field(default_factory=dict)  # per step name (Daemon.run)
    task_failures: dict = field(default_factory=dict)  # per task name: raised and restarted (Daemon.run)
    autopilot_setup_differs: int = 0  # PX4 parameters that differ from what the margins assume (autopilot_setup)
    autopilot_setup_unread: int = 0  # PX4 parameters the check asked for and never got


class Daemon:
    def __init__(self, cfg: DaemonConfig, start_map: EllipsoidSet | None, clock=time.monotonic,
                 recorder: Callable[[Command], None] | None = None):
        """recorder, if given, sees every command the control core produced (for reports and plots)."""
        self.cfg = cfg
        self.recorder = recorder
        self.clock = clock
        self._t0 = clock()
        f, u = cfg.filter, cfg.unseen_space
        # The filter's robot radius with its margins, and the ball around the start that counts as observed
        # (it must hold that radius and the voxels' rounding for the vehicle to sit inside the frontier).
        self.robot_rho_m = (max(f.robot_semi_axes_m) if f.robot_semi_axes_m is not None else f.robot_radius_m) \
            + f.epsilon_m + f.robust_margin_m
        self.vehicle_free_m = max(u.start_clearance_m, self.robot_rho_m + 1.5 * u.voxel_m)
        self.unseen = UnseenSpace(u.mode, u.creep_speed_mps, self.robot_rho_m, f.accel_limit_mps2,
                                  expect_record=False)
        self._splats = start_map if start_map is not None else EllipsoidSet.empty()
        if cfg.map.source == "ply" and cfg.map.ply_path and not (cfg.sensors.enabled and cfg.mapping.enabled):
            self.unseen.load_prior(cfg.map.ply_path)
        self.safety_filter = SafetyFilter(self.unseen.compose(self._splats), cfg.filter)
        self._map_time = clock()
        c = cfg.control
        e = cfg.estimate
        self.intake = StateIntake(consistency=ConsistentVelocity(e.velocity_consistency_s)
                                  if e.velocity_consistency_s > 0 else None)
        self.global_ref = GlobalReference()
        self.core = ControlCore(
            self.safety_filter,
            SafetyStateMachine(c.setpoint_timeout_s, c.odometry_timeout_s, max(c.brake_hover_s, 1e-3)),
            self.intake,
            ControlGains(c.velocity_tracking_gain_per_s, c.position_tracking_gain_per_s, c.brake_gain_per_s,
                         cfg.filter.accel_limit_mps2),
            filter_enabled=c.enabled,
            predictor=state_predictor(c),
            odometry_latency_s=c.odometry_latency_s,
            unseen=self.unseen,
            estimate=EstimateGuard(cfg.estimate.sigmas, cfg.estimate.max_margin_m, cfg.estimate.creep_speed_mps,
                                   cfg.estimate.unreported, cfg.estimate.report_timeout_s, f.alpha, f.beta,
                                   f.estimate_error_m, f.estimate_velocity_error_mps,
                                   max(c.actuation_lag_s, c.actuation_lag_z_s)),
            model_watch=ModelWatch(f.tracking_error_mps2, cfg.model_watch.window_s, cfg.model_watch.widen_margin_m,
                                   cfg.model_watch.speed_limit_mps, state_predictor(c, cfg.model_watch.slower_lag_s)
                                   if cfg.model_watch.slower_lag_s > 0 else None,
                                   cfg.model_watch.compare_window_s) if cfg.model_watch.enabled else None,
        )
        self.core.map_ready = start_map is not None
        self.gcs_names = [g.name for g in cfg.ground_stations]
        endpoints = [endpoint_for(VEHICLE, cfg.vehicle.url)] + [endpoint_for(g.name, g.url) for g in cfg.ground_stations]
        self.signing_clock: SigningClock | None = None
        self.signing = self._make_signing(cfg)
        self.relay = Relay(endpoints, intercept=self._intercept, signing=self.signing, trusted=(VEHICLE,),
                           settle=self._settle)
        self.mav = mavlink.MAVLink(None, srcSystem=cfg.vehicle.system_id, srcComponent=cfg.companion.component_id)
        self._encoders: dict[tuple[str, int, int], mavlink.MAVLink] = {}  # per (endpoint, system, component)
        self.counters = DaemonCounters()
        self.vehicle_seen = asyncio.Event()
        self.vehicle_armed: bool | None = None  # the autopilot's HEARTBEAT; None: not heard yet
        self._autopilot_heartbeat = asyncio.Event()  # set by each autopilot HEARTBEAT from the vehicle
        self._decide_now = asyncio.Event()  # a setpoint arrived: decide before the next tick
        # The decisions setpoints asked for, resolved once one has been sent; per ground station, the one
        # its last frame asked for, which its next frame waits for (`_settle`).
        self._decision_waiters: list[asyncio.Future] = []
        self._awaiting_decision: dict[str, asyncio.Future] = {}
        self._control_thread = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="control")
        self._deciding: concurrent.futures.Future | None = None
        # The event loop waits this long for a decision: the filter's own budget plus the thread hand-off.
        self._decision_budget_s = cfg.filter.time_budget_s + DECISION_HANDOFF_S
        self._last_command: Command | None = None
        self._throttle = Throttle(_THROTTLE_PERIOD_S)  # log lines and texts of the same kind: once a second
        self.links_up = False  # set once every endpoint is bound / connecting
        self.tlog = TlogWriter(cfg.telemetry.tlog_path) if cfg.telemetry.tlog_path else None
        self.perception = Perception(cfg, self.update_map, clock, self.vehicle_free_m)
        self.unseen.expect_record = self.perception.enabled and no_depth_report(self.perception.sources) is None
        self._unseen_said = None  # the guard state last announced
        self._estimate_said: str | None = None  # the estimate verdict's state last announced
        self._model_watch_said = False
        a = cfg.autopilot
        self.autopilot_setup = SetupCheck(Limits(f.accel_limit_mps2, a.max_offboard_loss_s, a.max_ekf2_delay_ms,
                                                 a.max_ekf2_tau_vel_s)) if a.check_setup else None
        # The speed limits (unseen space, the estimate, the model watch, the map's lag) shape the demand through it.
        self.core.governor = SpeedGovernor(c.reveal_distance_m, f.robot_radius_m + f.epsilon_m, f.accel_limit_mps2,
                                               c.speed_governor_gain_per_s, c.min_speed_limit_mps)
        if c.speed_governor and self.perception.enabled:
            self.core.map_lag_s = self.perception.map_lag_s

    def _make_signing(self, cfg: DaemonConfig) -> dict[str, LinkSigning]:
        """The LinkSigning of every endpoint with a key, sharing one clock and one stream table."""
        links = [(VEHICLE, "vehicle.signing", cfg.vehicle.signing)] + [
            (g.name, f"ground_stations[{i}].signing", g.signing) for i, g in enumerate(cfg.ground_stations)]
        if not any(s.enabled for _, _, s in links):
            return {}
        self.signing_clock = SigningClock(cfg.companion.signing_timestamp_path)
        streams = StreamTable()
        ids = {name: getattr(frame_dialect, f"MAVLINK_MSG_ID_{name}") for _, _, s in links for name in s.accept_unsigned}
        out = {}
        for name, key, s in links:
            if s.enabled:
                out[name] = LinkSigning(name, s.secret_key(key), s.link_id, self.signing_clock, streams,
                                        [ids[n] for n in s.accept_unsigned], system_id=cfg.vehicle.system_id)
        return out

    # -- the intercept: every frame passes here first ----------------------------------------------

    def _intercept(self, frame, from_endpoint: str) -> bool:
        if frame.msgid == mavlink.MAVLINK_MSG_ID_SETUP_SIGNING:
            # It carries a signing key in clear: the signing spec says never forward it, never log it.
            # Give the vehicle its key over USB.
            self.counters.refused["setup_signing"] = self.counters.refused.get("setup_signing", 0) + 1
            log.warning("setup_signing_dropped", endpoint=from_endpoint, src_system=frame.src_system,
                        src_component=frame.src_component, count=self.counters.refused["setup_signing"])
            return True
        if self.tlog is not None:
            self.tlog.write(strip_signature(frame.raw) if frame.signed else frame.raw)
        msg = frame.message()
        now = self.clock()
        if from_endpoint == VEHICLE:
            if msg is not None:
                self._from_vehicle(msg, frame, now)
            return False
        if not self.cfg.control.enabled or VEHICLE not in destinations(
                self.relay.table, from_endpoint, frame.src_system, frame.src_component, frame.target_system,
                frame.target_component, self.relay.endpoints):
            return False  # the filter is off (a plain relay), or it goes to other ground stations only
        row = undecoded_verdict(frame.msgid) if msg is None else verdict(msg, Context(self.cfg.policy,
                                                                                      self.vehicle_armed))
        if row.action is Action.PASS:
            return False
        if row.action is Action.REFUSE:
            self._refuse(msg, frame, from_endpoint, row.kind, row.reason)
            return True
        return self._take_setpoint(msg, frame, from_endpoint, row.kind, now)

    def _from_vehicle(self, msg, frame, now: float) -> None:
        """Telemetry from the vehicle feeds the state intake (it is relayed as well)."""
        # Only the autopilot speaks for the vehicle: PX4 forwards other components' messages (a VIO's
        # own ODOMETRY, in the VIO's frame; a camera's TIMESYNC) on links with forwarding on, and
        # taking those as the state mixed two frames (seen with PX4 SITL: the filter jumped between
        # the two every few samples and let the pilot through a wall).
        if (frame.src_system, frame.src_component) != self._target_autopilot():
            return
        kind = msg.get_type()
        if kind in _STATE_MESSAGES:
            self.counters.state_messages += 1
            self.intake.update(msg, now)
        if kind in ("ODOMETRY", "ESTIMATOR_STATUS"):
            self.core.estimate.update(msg, now)
        elif kind in _GLOBAL_REFERENCE_MESSAGES:
            self.global_ref.update(msg)
        elif kind == "EXTENDED_SYS_STATE":
            self.intake.landed_state = int(msg.landed_state)
        elif kind == "PARAM_VALUE" and self.autopilot_setup is not None:
            self.autopilot_setup.on_param_value(msg)
        elif kind == "HEARTBEAT":
            self.vehicle_seen.set()
            self._autopilot_heartbeat.set()
            armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            arming, self.vehicle_armed = armed and not self.vehicle_armed, armed
            if arming:
                self._say_autopilot_setup()
            if arming and self.unseen.mode != "ignore":
                try:
                    self._free_takeoff_column()
                except Exception as exc:  # noqa: BLE001 - the take-off stays limited to what was observed
                    log.error("takeoff_column_failed", error=f"{type(exc).__name__}: {exc}", exc_info=True)
        if self.autopilot_setup is not None and kind in _BOOT_CLOCK_MESSAGES:
            if self.autopilot_setup.on_boot_ms(int(msg.time_boot_ms)):
                log.warning("autopilot_rebooted", advice="its set-up is read back again")
        if kind in ("ODOMETRY", "TIMESYNC"):
            reply = self.perception.on_vehicle_message(msg, now)
            if reply is not None:
                self._send_own(reply, VEHICLE)

    def _take_setpoint(self, msg, frame, from_endpoint: str, kind: str, now: float) -> bool:
        """A setpoint the policy table filters: checked and stored, decided at once on the control thread."""
        local = msg
        if kind == "global_setpoint":
            local, why = local_from_global(msg, self.global_ref)
            if local is None:
                self.core.refusals[why] = self.core.refusals.get(why, 0) + 1
                self._refuse(msg, frame, from_endpoint, kind, why)
                return True
        age_s = now - frame.received_s
        if age_s > self.cfg.control.setpoint_timeout_s:
            # It waited (a stalled loop, a backlog) longer than a setpoint may: acting on it now would
            # execute an old demand as if it were fresh.
            self.counters.stale_setpoints += 1
            if self._throttle.due("stale_setpoint", now):
                log.warning("setpoint_dropped_stale", age_s=round(age_s, 3), count=self.counters.stale_setpoints)
            return True
        why = self.core.accept(local, frame.received_s)
        if why:
            self._refuse(msg, frame, from_endpoint, kind, why)
            return True
        self.counters.setpoints_filtered += 1
        self._decide_now.set()  # the safety tick decides on it at once, off the event loop
        waiter = asyncio.get_running_loop().create_future()
        self._decision_waiters.append(waiter)
        self._awaiting_decision[from_endpoint] = waiter
        return True

    def _settle(self, endpoint: str):
        """The relay's wait after a frame of `endpoint`: for a setpoint, its decision sent (module docstring)."""
        return self._awaiting_decision.pop(endpoint, None)

    def _refuse(self, msg, frame, from_endpoint: str, kind: str, reason: str) -> None:
        """Count it; answer it as its protocol expects a refusal (`_answer_refusal`); log and tell the GCS at
        most once a second per kind."""
        self.counters.refused[kind] = self.counters.refused.get(kind, 0) + 1
        if msg is not None:
            self._answer_refusal(msg, frame, from_endpoint)
        now = self.clock()
        if self._throttle.due(kind, now):
            log.warning("message_refused", kind=kind, reason=reason, endpoint=from_endpoint,
                        src_system=frame.src_system, count=self.counters.refused[kind])
            text = telemetry.statustext(f"SafeSplat refused {kind}", mavlink.MAV_SEVERITY_WARNING)
            self._send_own(text, from_endpoint)

    def _answer_refusal(self, msg, frame, from_endpoint: str) -> None:
        """The answer the refused message's protocol expects (companion.control.refusals), in the name of the
        component addressed (module docstring); a PARAM_SET's answer is a request to the vehicle."""
        v = self.cfg.vehicle
        answer = refusal_answer(msg, frame, v.system_id, v.autopilot_component_id)
        if answer is None:
            return
        reply, to_vehicle = answer
        if to_vehicle:
            self._send_own(reply, VEHICLE)
        else:
            self._send_own(reply, from_endpoint, self.answering_identity(frame))

    def answering_identity(self, frame) -> tuple[int, int] | None:
        """(system, component) a refusal ack comes from: the command's target component of the vehicle's
        system, the autopilot for a 0 (broadcast) target (see the module docstring for why not 191). None
        (the companion's own 191) for a target system that is not the vehicle's: the daemon speaks for no
        other system (and keeps no sequence counter per identity a sender makes up)."""
        v = self.cfg.vehicle
        if frame.target_system not in (0, v.system_id):
            return None
        return v.system_id, frame.target_component or v.autopilot_component_id

    def _pack(self, msg, endpoint: str, identity: tuple[int, int] | None = None) -> bytes:
        """`msg` packed (unsigned: the relay signs it per endpoint) as the companion, or as `identity`
        (system, component), with a sequence number of its own per endpoint and identity, so that each
        receiver sees an unbroken sequence (pymavlink's pack() does not advance it)."""
        key = (endpoint, *(identity or (self.mav.srcSystem, self.mav.srcComponent)))
        enc = self._encoders.get(key)
        if enc is None:
            enc = self._encoders[key] = mavlink.MAVLink(None, srcSystem=key[1], srcComponent=key[2])
        raw = msg.pack(enc)
        enc.seq = (enc.seq + 1) % 256
        return raw

    # -- commands to the vehicle, and telemetry ----------------------------------------------------

    def _send_own(self, msg, endpoint: str, identity: tuple[int, int] | None = None) -> None:
        raw = self._pack(msg, endpoint, identity)
        self.relay.send_own(raw, endpoint)
        if self.tlog is not None:
            self.tlog.write(raw)

    def _time_boot_ms(self) -> int:
        return int((self.clock() - self._t0) * 1000)

    def _apply(self, cmd: Command) -> None:
        if cmd.transition is not None:
            t = cmd.transition
            self.counters.transitions += 1
            log.info("safety_state", old=t.old.value, new=t.new.value, reason=t.reason)
            text = telemetry.transition_text(t)
            for name in self.gcs_names:
                self._send_own(text, name)
            sdnotify.status(f"{t.new.value}: {t.reason}")
        self._last_command = cmd
        if self.recorder is not None:
            self.recorder(cmd)
        self.core.sent(self.clock(), cmd.u_ned)
        if cmd.u_ned is None:
            return
        self.counters.setpoints_modified += cmd.changed
        status = cmd.result.status if cmd.result is not None else ""
        if status.startswith("recovering"):
            self._recovering(status)
        self.counters.filter_too_slow += status == STATUS_OVER_BUDGET
        sp = acceleration_setpoint(cmd.u_ned, cmd.demand, self._time_boot_ms(), *self._target_autopilot())
        self._send_own(sp, VEHICLE)
        self.counters.commands_sent += 1

    async def _supervised(self, name: str, loop) -> None:
        """Run the coroutine function `loop`; if it raises, log it with its traceback, count it and start
        it again after TASK_RESTART_S (a daemon task never dies silently; the safety tick's watchdog
        ping stops meanwhile, so systemd restarts a daemon whose tick keeps failing)."""
        while True:
            try:
                return await loop()
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # noqa: BLE001 - logged, counted and restarted
                failures = self.counters.task_failures
                failures[name] = failures.get(name, 0) + 1
                log.error("task_failed", task=name, error=f"{type(exc).__name__}: {exc}", failures=failures[name],
                          exc_info=True)
                await asyncio.sleep(TASK_RESTART_S)

    async def _safety_tick(self) -> None:
        """Decide and send a command every tick, and at once when a setpoint arrives. The decision (the
        control core and its filter) runs on the control thread; the event loop waits for it at most
        the filter's time budget and brakes when it has not come (module docstring)."""
        period = 1.0 / self.cfg.control.safety_tick_hz
        deadline = self.clock()
        while True:
            self._decide_now.clear()
            waiting, self._decision_waiters = self._decision_waiters, []
            self._apply(await self._decide(self.clock()))
            for fut in waiting:  # these setpoints' commands are out: their senders' next frames may go
                if not fut.done():
                    fut.set_result(None)
            sdnotify.watchdog()
            now = self.clock()
            # A setpoint's own decision, before the deadline, leaves the schedule alone: moving the deadline
            # on then left up to two periods between decisions (at 20 Hz setpoints the scheduled decisions
            # came ~38 ms apart instead of 20).
            if now >= deadline:
                deadline += period
                if deadline < now - period:  # fell behind (a stall): restart the schedule instead of bursting
                    deadline = now
            delay = deadline - self.clock()
            if delay > 0:
                try:
                    await wait_for(self._decide_now.wait(), delay)
                except asyncio.TimeoutError:
                    pass

    async def _decide(self, now: float) -> Command:
        """core.tick(now) on the control thread, or a braking command when it does not answer within
        the budget (the late answer is dropped; the next decisions brake until the thread is free)."""
        if self._deciding is not None and not self._deciding.done():
            return self._overrun(now, "the control thread is still on an earlier decision")
        future = self._control_thread.submit(self.core.tick, now)
        self._deciding = future
        try:
            return await wait_for(asyncio.wrap_future(future), self._decision_budget_s)
        except asyncio.TimeoutError:
            return self._overrun(now, f"no decision within {self._decision_budget_s * 1e3:.0f} ms")
        except Exception as exc:  # noqa: BLE001 - a failed decision brakes, never leaves the last command on
            log.error("decision_failed", error=f"{type(exc).__name__}: {exc}", exc_info=True)
            return self._overrun(now, f"the decision failed ({type(exc).__name__})")

    def _recovering(self, status: str) -> None:
        """Count a command that brings the vehicle back through a surface it crossed; say so (throttled)."""
        self.counters.recoveries += 1
        now = self.clock()
        if self._throttle.due("recovering", now):
            log.warning("recovering", status=status, count=self.counters.recoveries)
            self.say("SafeSplat: crossed a surface, bringing it back", "critical")

    def _overrun(self, now: float, why: str) -> Command:
        self.counters.decision_overruns += 1
        if self._throttle.due("decision_overrun", now):
            log.warning("decision_overrun", why=why, count=self.counters.decision_overruns)
        return self.core.braking(now, why)

    # -- map -------------------------------------------------------------------------------------

    def update_map(self, ellipsoids: EllipsoidSet) -> None:
        """Swap in a new map of splats, with the frontier of observed space as it is now (the filter builds
        its index first; the control loop never waits). Called from the mapping follower's thread: only
        single reference assignments here."""
        self._splats = ellipsoids
        self.unseen.refresh(self.perception.record_path)
        self.safety_filter.update_map(self.unseen.compose(ellipsoids))
        self._map_time = self.clock()
        self.core.map_ready = True

    def _free_takeoff_column(self) -> None:
        """The vehicle armed on the ground: the column above it counts as observed (config
        unseen_space.takeoff_column_m). The worker adds it to its record, or, with no worker, the daemon to
        the prior's (a copy, swapped in whole)."""
        vs = self.intake.state
        height = self.cfg.unseen_space.takeoff_column_m
        if vs is None or height <= 0 or self.intake.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR:
            return
        base = vs.position_ned
        log.info("takeoff_column", base_ned=[round(float(x), 3) for x in base], height_m=height,
                 radius_m=round(self.vehicle_free_m, 3))
        if self.perception.enabled:
            self.perception.online.worker.free_column(base, self.vehicle_free_m, height)
        elif self.unseen.mark_column(base, self.vehicle_free_m, height):
            threading.Thread(target=self._rebuild_map, name="takeoff-column", daemon=True).start()

    def _rebuild_map(self) -> None:
        """The filter's map again from the last splats and the record as it is now (off the event loop)."""
        try:
            self.update_map(self._splats)
        except Exception as exc:  # noqa: BLE001 - the filter keeps the map it has
            log.error("map_rebuild_failed", error=f"{type(exc).__name__}: {exc}", exc_info=True)

    # -- the daemon's own messages: status text, heartbeats, telemetry, counters ---------------------

    async def _watch_loop(self) -> None:
        """Measure how long the event loop is kept from its timers (LOOP_PROBE_S): counted, the worst kept,
        and a block of LOOP_BLOCK_S or more logged (throttled)."""
        while True:
            due = time.perf_counter() + LOOP_PROBE_S
            await asyncio.sleep(LOOP_PROBE_S)
            late_s = max(time.perf_counter() - due, 0.0)
            c = self.counters
            c.loop_late_max_ms = max(c.loop_late_max_ms, late_s * 1e3)
            if late_s >= LOOP_BLOCK_S:
                c.loop_blocks += 1
                if self._throttle.due("loop_block", self.clock()):
                    log.warning("event_loop_blocked", late_ms=round(late_s * 1e3, 1), count=c.loop_blocks)

    def say(self, text: str, severity: str = "info") -> None:
        """A STATUSTEXT to every ground station (severity "info", "warning" or "critical")."""
        level = {"info": mavlink.MAV_SEVERITY_INFO, "warning": mavlink.MAV_SEVERITY_WARNING,
                 "critical": mavlink.MAV_SEVERITY_CRITICAL}[severity]
        for name in self.gcs_names:
            self._send_own(telemetry.statustext(text, level), name)

    async def _heartbeat_to_vehicle(self) -> None:
        while True:
            self._send_own(telemetry.heartbeat(self.core.machine.state), VEHICLE)
            await asyncio.sleep(1.0 / self.cfg.companion.heartbeat_hz)

    async def _heartbeat_to_ground_stations(self) -> None:
        """After each autopilot HEARTBEAT (at most heartbeat_hz): the event is set while the relay
        handles that frame and this task resumes only once the relay has forwarded it (see the module
        docstring for why the order matters)."""
        while True:
            await self._autopilot_heartbeat.wait()
            self._autopilot_heartbeat.clear()
            hb = telemetry.heartbeat(self.core.machine.state)
            for name in self.gcs_names:
                self._send_own(hb, name)
            await asyncio.sleep(1.0 / self.cfg.companion.heartbeat_hz)

    async def _request_global_reference(self) -> None:
        """Ask the vehicle for GPS_GLOBAL_ORIGIN and HOME_POSITION (PX4 sends them on request and on
        change): often while either is unknown, now and then afterwards to notice an origin reset."""
        while True:
            for msg_id in (mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, mavlink.MAVLINK_MSG_ID_HOME_POSITION):
                req = mavlink.MAVLink_command_long_message(*self._target_autopilot(), mavlink.MAV_CMD_REQUEST_MESSAGE,
                                                           0, msg_id, 0, 0, 0, 0, 0, 0)
                self._send_own(req, VEHICLE)
            known = self.global_ref.origin is not None and self.global_ref.home_down_m is not None
            await asyncio.sleep(GLOBAL_REFERENCE_REQUEST_S[known])

    async def _check_autopilot_setup(self) -> None:
        """Read back the PX4 parameters the margins assume and say, once per autopilot boot, what differs
        (companion.control.autopilot_setup)."""
        check = self.autopilot_setup
        await self.vehicle_seen.wait()
        while True:
            now = self.clock()
            for name in check.due(now):
                self._send_own(mavlink.MAVLink_param_request_read_message(*self._target_autopilot(), name.encode(), -1),
                               VEHICLE)
            outcome = check.verdict(now)
            if outcome is not None:
                differ, unread = outcome
                self.counters.autopilot_setup_differs += len(differ)
                self.counters.autopilot_setup_unread += len(unread)
                for f in differ:
                    log.warning("autopilot_setup_differs", parameter=f.name, detail=f.detail)
                if unread:
                    log.warning("autopilot_setup_unread", parameters=unread,
                                advice="the daemon cannot vouch for these; check them on the autopilot")
                if not differ and not unread:
                    log.info("autopilot_setup_as_assumed", parameters=dict(check.values))
                self._say_autopilot_setup()
            await asyncio.sleep(0.2)

    def _say_autopilot_setup(self) -> None:
        """The autopilot set-up check's verdict to the ground stations (nothing before it is reached)."""
        if self.autopilot_setup is None or self.autopilot_setup.outcome is None:
            return
        differ, unread = self.autopilot_setup.outcome
        for f in differ:
            self.say(f.text, "warning")
        if unread:
            self.say(f"SafeSplat: {len(unread)} autopilot params unread", "warning")
        if not differ and not unread:
            self.say("SafeSplat: autopilot set-up as assumed")

    def _target_autopilot(self) -> tuple[int, int]:
        return self.cfg.vehicle.system_id, self.cfg.vehicle.autopilot_component_id

    async def _telemetry(self) -> None:
        while True:
            cmd = self._last_command
            res = cmd.result if cmd is not None else None
            h_min = res.h_min if res is not None else float("nan")
            du = cmd.intervention_mps2 if cmd is not None else 0.0
            unseen = self._unseen_state()
            self._announce_vehicle_watch()
            for m in telemetry.named_values(self._time_boot_ms(), h_min, du, self.safety_filter.map_size,
                                            self.clock() - self._map_time, unseen.code if unseen else math.nan):
                for name in self.gcs_names:
                    self._send_own(m, name)
            await asyncio.sleep(1.0 / self.cfg.telemetry.rate_hz)

    def _unseen_state(self):
        """The unseen-space guard's view of where the vehicle is now (None before a state); each change is
        logged and said to the ground stations."""
        vs = self.intake.state
        if vs is None:
            return None
        state = self.unseen.state(vs.position_ned, vs.velocity_ned)
        if state is not self._unseen_said:
            self._unseen_said = state
            log.info("unseen_space", state=state.name, mode=self.unseen.mode,
                     position_ned=[round(float(x), 2) for x in vs.position_ned],
                     record_voxels=None if self.unseen.record is None else len(self.unseen.record))
            self.say(state.text, "warning" if state is OUTSIDE else "info")
        return state

    def _announce_vehicle_watch(self) -> None:
        """Say each change of the estimate guard's verdict, and the model watch's latch once (logged too)."""
        v = self.core.estimate_verdict
        if v is not None and v.state != self._estimate_said:
            self._estimate_said = v.state
            log.info("estimate_guard", state=v.state, margin_m=round(v.margin_m, 3),
                     position_sigma_m=v.position_sigma_m, velocity_sigma_mps=v.velocity_sigma_mps)
            self.say(v.text, "info" if v.state == "trusted" else "warning")
        watch = self.core.model_watch
        if watch is not None and watch.latched and not self._model_watch_said:
            self._model_watch_said = True
            log.warning("model_watch_latched", reason=watch.reason, excess_mps2=round(watch.excess_mps2, 3),
                        rival_z=None if math.isnan(watch.rival_z) else round(watch.rival_z, 2),
                        tracking_error_mps2=watch.tracking_error_mps2, widen_margin_m=watch.widen_margin_m,
                        speed_limit_mps=watch.speed_limit_mps)
            self.say(MODEL_WATCH_TEXT, "critical")

    def counters_snapshot(self) -> dict:
        """Per-endpoint link counters, relay counters and the daemon's own, as plain dicts."""
        return {
            "links": {name: ep.counters.as_dict() for name, ep in self.relay.endpoints.items()},
            "relay": self.relay.counters.as_dict(),
            "daemon": vars(self.counters),
            "refusals": dict(self.core.refusals),
            "unseen_space": {"mode": self.unseen.mode, "state": None if self._unseen_said is None else self._unseen_said.name,
                             "record_voxels": None if self.unseen.record is None else len(self.unseen.record),
                             "frontier_discs": self.unseen.frontier_size(), "record_errors": self.unseen.load_errors},
            "speed_governor": {"enabled": self.core.governor is not None, "limited_ticks": self.core.speed_limited,
                               "errors": self.core.governor_errors, "last_error": self.core.last_governor_error},
            "state_rejected": dict(self.intake.rejected),
            "estimate": self._estimate_counters(),
            "model_watch": self._model_watch_counters(),
            "global_reference": {"origin_known": self.global_ref.origin is not None,
                                 "home_known": self.global_ref.home_down_m is not None,
                                 "origin_changes": self.global_ref.origin_changes,
                                 "rejected": self.global_ref.rejected},
            "signing": {name: sg.counters.as_dict() for name, sg in self.signing.items()},
            "perception": self.perception.counters(),
        }

    def _estimate_counters(self) -> dict:
        g, v = self.core.estimate, self.core.estimate_verdict
        c = self.intake.consistency
        return {"state": None if v is None else v.state, "margin_m": None if v is None else round(v.margin_m, 4),
                "reports": g.reports, "rejected": g.rejected,
                "velocity_correction_mps": None if c is None else round(math.hypot(*c.bias_mps), 4),
                "velocity_correction_max_mps": None if c is None else round(c.largest_mps, 4),
                "velocity_correction_restarts": None if c is None else c.restarts}

    def _model_watch_counters(self) -> dict:
        w = self.core.model_watch
        if w is None:
            return {"enabled": False}
        return {"enabled": True, "latched": w.latched, "reason": w.reason, "samples": w.samples,
                "excess_mps2": round(w.excess_mps2, 4), "excess_max_mps2": round(w.excess_max_mps2, 4),
                "rival_z": None if math.isnan(w.rival_z) else round(w.rival_z, 2)}

    async def _log_counters(self) -> None:
        while True:
            await asyncio.sleep(COUNTERS_LOG_PERIOD_S)
            snap = {"state": self.core.machine.state.value, **self.counters_snapshot()}
            log.info("counters", **snap)
            if self.cfg.telemetry.status_path:
                write_status(self.cfg.telemetry.status_path, snap)

    # -- lifecycle -------------------------------------------------------------------------------

    async def run(self, stop: asyncio.Event) -> None:
        sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        await self.relay.start()
        self.links_up = True
        # Everything allocated so far (modules: torch, numba, the map) lives as long as the process. A
        # full garbage collection that walks it stalled the safety tick for ~100 ms (bench pipeline);
        # frozen objects are never walked again.
        gc.collect()
        gc.freeze()
        loops = [("safety_tick", self._safety_tick), ("heartbeat_vehicle", self._heartbeat_to_vehicle),
                 ("heartbeat_gcs", self._heartbeat_to_ground_stations), ("telemetry", self._telemetry),
                 ("log_counters", self._log_counters), ("loop_watch", self._watch_loop)]
        if self.cfg.control.enabled and self.cfg.policy.global_setpoints == "convert":
            loops.append(("global_reference", self._request_global_reference))
        if self.autopilot_setup is not None:
            loops.append(("autopilot_setup", self._check_autopilot_setup))
        if self.perception.enabled:
            loops.append(("perception", lambda: self.perception.run(self.say, lambda m: self._send_own(m, VEHICLE))))
        tasks = [asyncio.create_task(self._supervised(name, loop), name=name) for name, loop in loops]
        log.info("daemon_started", endpoints=list(self.relay.endpoints), map_size=self.safety_filter.map_size,
                 filter_enabled=self.cfg.control.enabled)
        for name, sg in self.signing.items():
            log.info("signing_enabled", endpoint=name, link_id=sg.link_id,
                     accept_unsigned=sorted(sg.accept_unsigned_ids))
        if self.signing and not self.cfg.companion.signing_timestamp_path:
            log.warning("signing_timestamp_not_persisted",
                        advice="set companion.signing_timestamp_path so signing timestamps never go back "
                               "across restarts when the clock is not set (no RTC, no NTP)")
        try:
            waiter = asyncio.create_task(self.vehicle_seen.wait())
            stopper = asyncio.create_task(stop.wait())
            await asyncio.wait({waiter, stopper}, return_when=asyncio.FIRST_COMPLETED)
            if self.vehicle_seen.is_set():
                log.info("vehicle_link_up", map_ready=self.core.map_ready)
                sdnotify.ready(f"vehicle link up, map {self.safety_filter.map_size} ellipsoids")
            await stopper
        finally:
            await self._shutdown_step("sdnotify_stopping", sdnotify.stopping)
            for t in tasks + [waiter]:
                t.cancel()
            # Shutdown is bounded: a part that does not stop in time is logged and left behind (the
            # mapping worker is a daemon process; it cannot outlive this one).
            _, stuck = await asyncio.wait(tasks + [waiter], timeout=SHUTDOWN_TASKS_S)
            if stuck:
                log.error("shutdown_tasks_stuck", tasks=sorted(t.get_name() for t in stuck), waited_s=SHUTDOWN_TASKS_S)
            await self._shutdown_step("control_thread_stop",
                                      lambda: self._control_thread.shutdown(wait=False, cancel_futures=True))
            await self._shutdown_step("online_mapping_stop", self._stop_mapping)
            await self._shutdown_step("relay_close", self.relay.close)
            if self.tlog is not None:
                await self._shutdown_step("tlog_close", self.tlog.close)
            await self._shutdown_step("daemon_stopped_log",
                                      lambda: log.info("daemon_stopped", **self.counters_snapshot()))

    async def _shutdown_step(self, step: str, action: Callable[[], object]) -> None:
        """action() (awaited when it returns an awaitable). An error is logged and counted and the
        shutdown goes on: a mapping stop that fails must not leave the links open or the tlog unflushed."""
        try:
            result = action()
            if inspect.isawaitable(result):
                await result
        except Exception as exc:  # noqa: BLE001 - every later step still runs
            failed = self.counters.shutdown_steps_failed
            failed[step] = failed.get(step, 0) + 1
            log.error("shutdown_step_failed", step=step, error=f"{type(exc).__name__}: {exc}", exc_info=True)

    async def _stop_mapping(self) -> None:
        """Stop the mapping worker (it saves the map first) within SHUTDOWN_MAPPING_S, on a daemon
        thread that is left behind if it overruns; its error is raised here."""
        t_stop = time.monotonic()
        stopping = on_daemon_thread(self.perception.stop, "online-mapping-stop")
        try:
            await wait_for(stopping, SHUTDOWN_MAPPING_S)
        except asyncio.TimeoutError:
            log.error("online_mapping_stop_stuck", waited_s=SHUTDOWN_MAPPING_S)
            return
        if self.perception.enabled:
            log.info("online_mapping_stopped", seconds=round(time.monotonic() - t_stop, 3))
