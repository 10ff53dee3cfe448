"""The autopilot's set-up that the filter's margins rest on, read back from PX4 and checked, never written.

The filter plans with an acceleration limit and margins measured on one estimator set-up; PX4's own parameters
decide whether the vehicle can do what the filter plans and how stale its estimate is. At start and after each
autopilot reboot the daemon reads these by name (PARAM_REQUEST_READ) and says once, per parameter, what differs
and what that means:

  * MPC_TILTMAX_AIR, deg, >= atan(a / g) (a = filter.accel_limit_mps2): PX4 limits the tilt of an acceleration
    setpoint's thrust to it (mc_pos_control PositionControl::_accelerationControl), so a smaller one cuts the
    horizontal braking the barrier counts on.
  * MPC_THR_MAX / MPC_THR_HOVER: PX4 turns a vertical acceleration into thrust by the hover thrust, so the most
    it climbs at is g (MPC_THR_MAX / MPC_THR_HOVER - 1); below a the barrier's upward braking (falling onto a
    floor) is cut. MPC_THR_MIN / MPC_THR_HOVER likewise: g (1 - MPC_THR_MIN / MPC_THR_HOVER) down (under a
    ceiling).
  * COM_OF_LOSS_T, s, <= autopilot.max_offboard_loss_s: how long PX4 flies the last setpoint if the companion
    falls silent (a dead daemon's last command is the only one the vehicle then has).
  * EKF2_DELAY_MAX, ms, <= autopilot.max_ekf2_delay_ms and EKF2_TAU_VEL, s, <= autopilot.max_ekf2_tau_vel_s:
    EKF2's fusion horizon and its output filter's velocity time constant. The estimate margins (filter.estimate_*
    floors) were measured with EKF2 set up for the VIO (20 ms, 0.1 s); with PX4's defaults (200 ms, 0.25 s) its
    output trailed the vehicle by up to 8 cm and 0.1 m/s RMS (config/default.yaml, filter.estimate_error_m).

A parameter that does not answer after `READ_ATTEMPTS` requests is said to be unread (the check cannot vouch for
it); a reboot (the autopilot's time_boot_ms going back) starts the check again. The daemon says the verdict again
at each arming: a ground station that connected after the start hears it when it matters.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

G_MPS2 = 9.80665
READ_ATTEMPTS = 5
RETRY_S = 1.0
#: A bound's relative slack: PARAM_VALUE carries float32, whose 7 digits are all there is.
FLOAT32_TOLERANCE = 1e-6
#: time_boot_ms going back by more than this is a reboot, not reordering.
REBOOT_JUMP_MS = 2000

PARAMETERS = ("MPC_TILTMAX_AIR", "MPC_THR_MAX", "MPC_THR_MIN", "MPC_THR_HOVER", "COM_OF_LOSS_T", "EKF2_DELAY_MAX",
              "EKF2_TAU_VEL")
_INTEGER_TYPES = (mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_UINT32, mavlink.MAV_PARAM_TYPE_INT16,
                  mavlink.MAV_PARAM_TYPE_UINT16, mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_UINT8)


@dataclass(frozen=True)
class Limits:
    """What the daemon's config assumes: accel_limit_mps2 (filter, m/s^2) and the bounds of config `autopilot`
    (0: not checked)."""

    accel_limit_mps2: float
    max_offboard_loss_s: float = 0.0
    max_ekf2_delay_ms: float = 0.0
    max_ekf2_tau_vel_s: float = 0.0


def param_value(msg) -> tuple[str, float]:
    """(name, value) of a PARAM_VALUE, integers decoded from PX4's byte-wise encoding in the float field."""
    raw = msg.param_id
    name = (raw.decode("ascii", "replace") if isinstance(raw, bytes) else str(raw)).split("\x00")[0]
    value = float(msg.param_value)
    if msg.param_type in _INTEGER_TYPES:
        return name, float(struct.unpack("<i", struct.pack("<f", value))[0])
    return name, float(f"{value:.7g}")  # a float32's digits: 0.1, not 0.10000000149


@dataclass(frozen=True)
class Finding:
    """A parameter that differs from what the daemon assumes: its name, the STATUSTEXT (at most 50 characters)
    and the log line's detail."""

    name: str
    text: str
    detail: str


def findings(values: dict[str, float], limits: Limits) -> list[Finding]:
    """The parameters in `values` that differ from what `limits` assume (module docstring)."""
    out = []
    a = limits.accel_limit_mps2
    tilt = values.get("MPC_TILTMAX_AIR")
    need_tilt = math.degrees(math.atan(a / G_MPS2))
    if tilt is not None and tilt * (1 + FLOAT32_TOLERANCE) < need_tilt:
        out.append(Finding("MPC_TILTMAX_AIR", f"SafeSplat: MPC_TILTMAX_AIR {tilt:g} cuts braking",
                           f"{tilt:g} deg < {need_tilt:.1f}: brakes at {G_MPS2 * math.tan(math.radians(tilt)):.1f} "
                           f"of the {a:g} m/s^2 planned"))
    hover = values.get("MPC_THR_HOVER")
    if hover is not None and hover > 0:
        if (t_max := values.get("MPC_THR_MAX")) is not None and (up := G_MPS2 * (t_max / hover - 1)) < a:
            out.append(Finding("MPC_THR_MAX", f"SafeSplat: MPC_THR_MAX {t_max:g} cuts up braking",
                               f"at hover thrust {hover:g} accelerates up at {max(0.0, up):.1f} of the {a:g} m/s^2 "
                               "planned"))
        if (t_min := values.get("MPC_THR_MIN")) is not None and (down := G_MPS2 * (1 - t_min / hover)) < a:
            out.append(Finding("MPC_THR_MIN", f"SafeSplat: MPC_THR_MIN {t_min:g} cuts down braking",
                               f"at hover thrust {hover:g} accelerates down at {max(0.0, down):.1f} of the {a:g} "
                               "m/s^2 planned"))
    for name, limit, unit, meaning in (
            ("COM_OF_LOSS_T", limits.max_offboard_loss_s, "s", "PX4 flies a silent companion's last setpoint that long"),
            ("EKF2_DELAY_MAX", limits.max_ekf2_delay_ms, "ms", "the estimate trails the vehicle beyond the margins"),
            ("EKF2_TAU_VEL", limits.max_ekf2_tau_vel_s, "s", "the estimate trails the vehicle beyond the margins")):
        if limit and (v := values.get(name)) is not None and v > limit * (1 + FLOAT32_TOLERANCE):
            out.append(Finding(name, f"SafeSplat: {name} {v:g} > {limit:g} {unit}", f"{v:g} {unit} > {limit:g}: {meaning}"))
    return out


@dataclass
class SetupCheck:
    """The read-back of PARAMETERS from one autopilot boot and its verdict (module docstring)."""

    limits: Limits
    values: dict[str, float] = field(default_factory=dict)
    attempts: int = 0
    last_request_s: float = -math.inf
    reported: bool = False
    boot_ms: int | None = None
    outcome: tuple[list[Finding], list[str]] | None = None  # the verdict of this boot, once reached

    def due(self, now: float) -> list[str]:
        """The names to request now (none while waiting RETRY_S, or once reported)."""
        if self.reported or now - self.last_request_s < RETRY_S:
            return []
        missing = [n for n in PARAMETERS if n not in self.values]
        if missing and self.attempts < READ_ATTEMPTS:
            self.attempts += 1
            self.last_request_s = now
            return missing
        return []

    def on_param_value(self, msg) -> None:
        name, value = param_value(msg)
        if name in PARAMETERS and math.isfinite(value):
            self.values[name] = value

    def on_boot_ms(self, boot_ms: int) -> bool:
        """Note the autopilot's time_boot_ms; True (and the check restarted) when it went back: a reboot."""
        rebooted = self.boot_ms is not None and boot_ms + REBOOT_JUMP_MS < self.boot_ms
        self.boot_ms = boot_ms
        if rebooted:
            self.values.clear()
            self.attempts, self.last_request_s, self.reported, self.outcome = 0, -math.inf, False, None
        return rebooted

    def verdict(self, now: float) -> tuple[list[Finding], list[str]] | None:
        """Once, when every parameter answered or the attempts ran out: (findings, names never read)."""
        if self.reported:
            return None
        unread = [n for n in PARAMETERS if n not in self.values]
        if unread and (self.attempts < READ_ATTEMPTS or now - self.last_request_s < RETRY_S):
            return None
        self.reported = True
        self.outcome = (findings(self.values, self.limits), unread)
        return self.outcome
