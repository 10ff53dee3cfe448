"""Real PX4 SITL (SIH quadrotor X, headless) as the reference test vehicle: launch, ground truth, VIO.

It needs a build of PX4's `px4_sitl_default` (`../shared/px4-sitl/build.sh`, about 5 min) named by
the environment variable PX4_SITL_BUILD (.../PX4-Autopilot/build/px4_sitl_default); `build_dir()`
returns None without one, and the tests that need it skip with `ENABLE_HINT`.

    with Px4Sitl(build_dir()) as px4:           # fresh parameters, ready for take-off
        url = px4.ports.companion_url           # the daemon's vehicle link: udpin:127.0.0.1:14540
        px4.truth.latest()                      # SIH's true state, local NED

Ports of instance i (localhost), and PX4's quirks on them:
- offboard / onboard link: PX4 sends from 14580+i to 14540+i (ODOMETRY, HIGHRES_IMU, TIMESYNC...). The
  first packet into 14580+i fixes where PX4 replies for the rest of the run, so the companion listens on
  14540+i (`ports.companion_url`) and answers from there.
- GCS link: PX4 sends from 18570+i to 14550 (the same latching); STATUSTEXT only after it has heard a
  HEARTBEAT of type GCS on that link.
- ground truth: HIL_STATE_QUATERNION from 19450+i to 19410+i (25 Hz; the harness asks for 100 Hz).
- payload link: PX4 listens on 14280+i; the harness's external vision goes there.
PX4 is armable once the commander prints "Ready for takeoff" (about 7 s after launch; earlier arming is
refused); armed on the ground it disarms itself after COM_DISARM_PRFLT (10 s).

Ground truth (`TruthLog`, written by a relay process of its own) is SIH's own state: HIL_STATE_QUATERNION's
latitude / longitude / altitude projected about SIH's origin (SIH_LOC_LAT0 / LON0 / H0) with PX4's
azimuthal-equidistant projection, exactly as SIH computes its local ground truth. That local NED frame has its origin at the spawn point
on the ground. Flights are judged on it, never on the EKF.

Position source. SIH's simulated GPS has 0.2 m horizontal and 0.5 m vertical white noise, and EKF2's
estimate was 0.1-0.4 m off the truth with it (measured here, at rest and in flight): more than any
safety margin of the filter. This product flies indoors on a visual-inertial odometry, so by default
(`position_source="vision"`) the harness plays that VIO: the relay sends PX4 an ODOMETRY (pose and
velocity, MAV_ESTIMATOR_TYPE_VISION) made from the ground truth at 50 Hz, and EKF2 fuses it instead of
GPS, barometer and magnetometer, with its vision noise floors lowered to what the feed has (EKF2_EVP_NOISE
0.01 m, EKF2_EVV_NOISE 0.02 m/s; at the defaults, 0.1, EKF2 trailed the truth by 3-7 cm near a wall).
EKF2 fuses at a delayed time horizon EKF2_DELAY_MAX behind the present (default 200 ms, and never less than
any sensor's EKF2_*_DELAY, used or not) and its output, what PX4 sends as ODOMETRY and LOCAL_POSITION_NED,
is that solution carried to the present on the IMU and pulled towards it with the time constant
EKF2_TAU_VEL (0.25 s). With the defaults the output was off the truth by up to 7 cm and 0.23 m/s (2.7 cm
and 8 cm/s RMS on the worst axis across a push, on PX4's own clock from its log: vehicle_local_position
against vehicle_local_position_groundtruth; `python -m sitl_tests.px4_estimate`) while the fused solution
was within 2 cm/s, and the robot sphere touched a wall of the corner push by 7 cm. A VIO-only vehicle has
no slow sensor: the harness sets the horizon to 20 ms (the unused sensors' delays to 0) and EKF2_TAU_VEL to
0.1 s; the output is then within 0.8 cm and 3.8 cm/s RMS on the worst axis (px4_telemetry.
PX4_SIH_ESTIMATE_ERROR) and every push case keeps clear. README, 'Real PX4 SITL', asks the same of a
VIO-only vehicle. The relay runs in a process of its own: from the test's process, behind the pilot and a daemon, the
VIO reached PX4 up to 200 ms late and EKF2, which fuses it as fresh, was off by as much. The EKF's local
frame is then the truth frame, so a map made in that frame is where the scene is. "gps" keeps PX4's
defaults (GPS + barometer + magnetometer; the map and the truth then differ by the EKF's error).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sitl_tests.mavlink_link import UdpLink

BUILD_ENV = "PX4_SITL_BUILD"
ENABLE_HINT = (f"real PX4 SITL: set {BUILD_ENV}=<PX4-Autopilot>/build/px4_sitl_default to run these "
               "(README, 'Real PX4 SITL')")

#: SIH's origin (sih_params.c defaults), as SIH holds them: float32 parameters.
SIH_ORIGIN_LAT_DEG = float(np.float32(47.397742))
SIH_ORIGIN_LON_DEG = float(np.float32(8.545594))
SIH_ORIGIN_ALT_M = float(np.float32(489.4))
EARTH_RADIUS_M = 6371000.0  # PX4's CONSTANTS_RADIUS_OF_EARTH, used by its map projection

#: EKF2 set-up for the external-vision position source (module docstring).
VISION_PARAMS = {"EKF2_EV_CTRL": 15, "EKF2_GPS_CTRL": 0, "EKF2_HGT_REF": 3, "EKF2_BARO_CTRL": 0, "EKF2_MAG_TYPE": 5,
                 "EKF2_EVP_NOISE": 0.01, "EKF2_EVV_NOISE": 0.02, "EKF2_EVP_GATE": 20, "EKF2_EVV_GATE": 20,
                 "EKF2_EV_DELAY": 5, "EKF2_RNG_CTRL": 0, "EKF2_DELAY_MAX": 20, "EKF2_TAU_VEL": 0.1,
                 **{f"EKF2_{s}_DELAY": 0 for s in ("GPS", "BARO", "MAG", "RNG", "ASP", "OF", "AVEL")}}
TRUTH_RATE_HZ = 100
VISION_RATE_HZ = 50
READY_LINE = "Ready for takeoff"


def build_dir() -> Path | None:
    """The PX4 SITL build named by PX4_SITL_BUILD, or None when the variable is unset or empty. A set
    variable that names no build is an error, not a skip: whoever set it wants these tests to run."""
    value = os.environ.get(BUILD_ENV, "").strip()
    if not value:
        return None
    path = Path(value).expanduser()
    if not (path / "bin" / "px4").is_file():
        raise FileNotFoundError(f"{BUILD_ENV}={value}: no bin/px4 there (build it with ../shared/px4-sitl/build.sh)")
    return path.resolve()


@dataclass(frozen=True)
class Px4Ports:
    """The UDP ports of PX4 SITL instance `instance` (module docstring)."""

    instance: int = 0

    @property
    def offboard_px4(self) -> int:
        return 14580 + self.instance

    @property
    def offboard_peer(self) -> int:
        return 14540 + self.instance

    @property
    def gcs_px4(self) -> int:
        return 18570 + self.instance

    @property
    def truth_peer(self) -> int:
        return 19410 + self.instance

    @property
    def truth_px4(self) -> int:
        return 19450 + self.instance

    @property
    def payload_px4(self) -> int:
        return 14280 + self.instance

    @property
    def companion_url(self) -> str:
        """The daemon's `vehicle.url` for this instance."""
        return f"udpin:127.0.0.1:{self.offboard_peer}"


def project_ned(lat_deg, lon_deg, alt_m) -> np.ndarray:
    """(N, 3) local NED, m, of latitude / longitude / altitude about SIH's origin: PX4's
    MapProjection::project (azimuthal equidistant on a sphere), z = -(alt - origin alt)."""
    lat, lon = np.radians(np.asarray(lat_deg, float)), np.radians(np.asarray(lon_deg, float))
    lat0, lon0 = math.radians(SIH_ORIGIN_LAT_DEG), math.radians(SIH_ORIGIN_LON_DEG)
    cos_dlon = np.cos(lon - lon0)
    c = np.clip(math.sin(lat0) * np.sin(lat) + math.cos(lat0) * np.cos(lat) * cos_dlon, -1.0, 1.0)
    ang = np.arccos(c)
    k = np.where(np.abs(ang) > 1e-12, ang / np.where(np.abs(ang) > 1e-12, np.sin(ang), 1.0), 1.0)
    x = k * (math.cos(lat0) * np.sin(lat) - math.sin(lat0) * np.cos(lat) * cos_dlon) * EARTH_RADIUS_M
    y = k * np.cos(lat) * np.sin(lon - lon0) * EARTH_RADIUS_M
    return np.stack([x, y, -(np.asarray(alt_m, float) - SIH_ORIGIN_ALT_M)], axis=-1)


@dataclass(frozen=True)
class TruthSample:
    """SIH's true state: t_s (time.monotonic() on arrival, s: PX4 leaves HIL_STATE_QUATERNION.time_usec 0),
    p_ned (m), v_ned (m/s), q_wxyz (body -> NED)."""

    t_s: float
    p_ned: np.ndarray
    v_ned: np.ndarray
    q_wxyz: np.ndarray


#: One ground-truth record of the truth log: t (time.monotonic(), s), p (3, m), v (3, m/s), q (4), float64.
RECORD = np.dtype([("t", "<f8"), ("p", "<f8", 3), ("v", "<f8", 3), ("q", "<f8", 4)])


class TruthLog:
    """The ground truth as the relay process (`python -m sitl_tests.px4_sitl`) appends it to `path`: one
    RECORD per HIL_STATE_QUATERNION, stamped with time.monotonic() on arrival (a clock every process
    shares). Read while written; a partial last record is ignored."""

    def __init__(self, path: Path):
        self.path = Path(path)

    def _read(self) -> np.ndarray:
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            return np.zeros(0, RECORD)
        return np.frombuffer(data[: len(data) - len(data) % RECORD.itemsize], RECORD)

    def latest(self) -> TruthSample | None:
        try:
            with open(self.path, "rb") as f:
                f.seek(0, os.SEEK_END)
                end = f.tell() - f.tell() % RECORD.itemsize
                if end == 0:
                    return None
                f.seek(end - RECORD.itemsize)
                r = np.frombuffer(f.read(RECORD.itemsize), RECORD)[0]
        except FileNotFoundError:
            return None
        return TruthSample(float(r["t"]), r["p"].copy(), r["v"].copy(), r["q"].copy())

    def arrays(self, since_s: float = -math.inf) -> dict[str, np.ndarray]:
        """t_s (N,), p_ned (N,3), v_ned (N,3) of the samples that arrived since `since_s` (monotonic)."""
        r = self._read()
        r = r[r["t"] >= since_s]
        return {"t_s": r["t"].copy(), "p_ned": r["p"].copy(), "v_ned": r["v"].copy()}


def relay_truth(truth_port: int, log_path: Path, vision_port: int | None, vision_noise_m: float = 0.0,
                seed: int = 0, stop: threading.Event | None = None) -> None:
    """The relay's loop: HIL_STATE_QUATERNION on `truth_port` -> a RECORD appended to `log_path` and,
    with `vision_port`, the VIO ODOMETRY of every second sample to PX4's payload link (50 Hz of 100).
    It runs in a process of its own so that nothing in the test's process (the pilot, a daemon)
    delays the VIO that PX4's EKF fuses as fresh."""
    link = UdpLink(f"udpin:127.0.0.1:{truth_port}")
    vision = None
    if vision_port is not None:
        vision = mavlink.MAVLink(UdpLink(f"udpout:127.0.0.1:{vision_port}"), srcSystem=1,
                                 srcComponent=mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)
    rng = np.random.default_rng(seed)
    var_p, var_v = max(vision_noise_m, 0.005) ** 2, 0.01 ** 2
    pose_cov = [var_p, 0, 0, 0, 0, 0, var_p, 0, 0, 0, 0, var_p, 0, 0, 0, 1e-4, 0, 0, 1e-4, 0, 1e-4]
    vel_cov = [var_v, 0, 0, 0, 0, 0, var_v, 0, 0, 0, 0, var_v, 0, 0, 0, math.nan, 0, 0, math.nan, 0, math.nan]
    n = 0
    with open(log_path, "ab", buffering=0) as out:
        while stop is None or not stop.is_set():
            for msg, _ in link.recv(0.05):
                if msg.get_type() != "HIL_STATE_QUATERNION":
                    continue
                rec = np.zeros(1, RECORD)
                rec["t"] = msg.arrival_monotonic_s
                rec["p"] = project_ned(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
                rec["v"] = np.array([msg.vx, msg.vy, msg.vz], float) / 100.0
                rec["q"] = np.array(msg.attitude_quaternion, float)
                out.write(rec.tobytes())
                n += 1
                if vision is None or n % (TRUTH_RATE_HZ // VISION_RATE_HZ):
                    continue
                p = rec["p"][0] + (rng.normal(0.0, vision_noise_m, 3) if vision_noise_m > 0 else 0.0)
                # time_usec 0: PX4 stamps it on arrival (no TIMESYNC on this link).
                vision.odometry_send(0, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED, *map(float, p),
                                     [float(x) for x in rec["q"][0]], *map(float, rec["v"][0]), math.nan, math.nan,
                                     math.nan, pose_cov, vel_cov, 0, mavlink.MAV_ESTIMATOR_TYPE_VISION, 100)


def send_origin(vision_port: int) -> None:
    """SET_GPS_GLOBAL_ORIGIN at SIH's origin, altitude 0, to PX4's payload link: with it EKF2 has a
    global position on vision alone, so the modes that need one (Hold, Take-off, Land, Return) and arming
    in them work. (At SIH's 489.4 m EKF2 put the local z at +489 m: it takes the vision's z as the height
    above the origin.)"""
    link = UdpLink(f"udpout:127.0.0.1:{vision_port}")
    try:
        mavlink.MAVLink(link, srcSystem=1, srcComponent=mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
                        ).set_gps_global_origin_send(1, round(SIH_ORIGIN_LAT_DEG * 1e7), round(SIH_ORIGIN_LON_DEG * 1e7),
                                                     0, 0)
    finally:
        link.close()


class Px4Sitl:
    """One headless PX4 SITL SIH instance from `build`, started from the airframe defaults.

    params: PX4 parameter overrides (name -> value), applied at start-up (PX4_PARAM_<NAME>).
    position_source: "vision" (default; the harness's VIO, see the module docstring) or "gps".
    log_path: PX4's console output (default: px4_<instance>.log in the build folder).
    logger_topics: the lines of etc/logging/logger_topics.txt for this run (what PX4's logger records, replacing its
        profile's set); None: the default profile (a file left by an earlier run is removed).
    """

    def __init__(self, build: Path, instance: int = 0, params: dict[str, float] | None = None,
                 position_source: str = "vision", vision_noise_m: float = 0.0, log_path: Path | None = None,
                 ready_timeout_s: float = 90.0, logger_topics: str | None = None):
        if position_source not in ("vision", "gps"):
            raise ValueError(f"position_source {position_source!r}: 'vision' or 'gps'")
        self.build = Path(build)
        self.ports = Px4Ports(instance)
        self.params = {**(VISION_PARAMS if position_source == "vision" else {}), **(params or {})}
        self.position_source = position_source
        self.vision_noise_m = vision_noise_m
        self.log_path = Path(log_path) if log_path else self.build / f"px4_{instance}.log"
        self.ready_timeout_s = ready_timeout_s
        self.logger_topics = logger_topics
        self.proc: subprocess.Popen | None = None
        self.relay: subprocess.Popen | None = None
        self.truth = TruthLog(self.log_path.with_name(self.log_path.stem + "_truth.bin"))
        self._log_file = None

    @property
    def rootfs(self) -> Path:
        i = self.ports.instance
        return self.build / "rootfs" if i == 0 else self.build / "rootfs" / str(i)

    def start(self) -> "Px4Sitl":
        """Launch with fresh parameters and stored missions, start the truth listener (and the vision
        feed), and return once PX4 is ready for take-off (RuntimeError with the log's tail if not)."""
        i = self.ports.instance
        self.rootfs.mkdir(parents=True, exist_ok=True)
        for name in ("parameters.bson", "parameters_backup.bson", "dataman"):
            (self.rootfs / name).unlink(missing_ok=True)
        topics = self.rootfs / "etc" / "logging" / "logger_topics.txt"
        topics.unlink(missing_ok=True)
        if self.logger_topics is not None:
            topics.parent.mkdir(parents=True, exist_ok=True)
            topics.write_text(self.logger_topics)
        Path(f"/tmp/px4-sock-{i}").unlink(missing_ok=True)
        self.truth.path.unlink(missing_ok=True)
        relay = [sys.executable, "-m", "sitl_tests.px4_sitl", "--truth-port", str(self.ports.truth_peer),
                 "--log", str(self.truth.path)]
        if self.position_source == "vision":
            relay += ["--vision-port", str(self.ports.payload_px4), "--vision-noise", str(self.vision_noise_m)]
        self.relay = subprocess.Popen(relay, stdin=subprocess.DEVNULL, start_new_session=True)
        env = {**os.environ, "PX4_SYS_AUTOSTART": "10040", "PX4_SIMULATOR": "sihsim", "PX4_SIM_MODEL": "sihsim_quadx",
               **{f"PX4_PARAM_{k}": str(v) for k, v in self.params.items()}}
        self._log_file = open(self.log_path, "w")
        self.proc = subprocess.Popen([str(self.build / "bin" / "px4"), "-d", *(["-i", str(i)] if i else [])],
                                     cwd=self.build, env=env, stdin=subprocess.DEVNULL, stdout=self._log_file,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        try:
            self._wait_ready()
            self.shell("mavlink", "stream", "-r", str(TRUTH_RATE_HZ), "-s", "HIL_STATE_QUATERNION",
                       "-u", str(self.ports.truth_px4))
        except BaseException:
            self.stop()
            raise
        return self

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + self.ready_timeout_s
        while time.monotonic() < deadline:
            if self.position_source == "vision":
                send_origin(self.ports.payload_px4)  # until PX4 takes it (ready for take-off needs a global position)
            if self.proc.poll() is not None:
                raise RuntimeError(f"PX4 exited during start-up (code {self.proc.returncode}):\n{self.log_tail()}")
            if self.relay.poll() is not None:
                raise RuntimeError(f"the ground-truth relay exited (code {self.relay.returncode})")
            if READY_LINE in self.log_text() and self.truth.latest() is not None:
                return
            time.sleep(0.2)
        raise RuntimeError(f"PX4 not ready for take-off after {self.ready_timeout_s:.0f} s:\n{self.log_tail()}")

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def log_tail(self, lines: int = 30) -> str:
        return "\n".join(self.log_text().splitlines()[-lines:])

    def shell(self, command: str, *args: str, timeout_s: float = 20.0) -> str:
        """Run a PX4 shell command on this instance (bin/px4-<command> --instance i ...); its output."""
        exe = self.build / "bin" / f"px4-{command}"
        out = subprocess.run([str(exe), "--instance", str(self.ports.instance), *args], cwd=self.build,
                             capture_output=True, text=True, timeout=timeout_s)
        if out.returncode != 0:
            raise RuntimeError(f"px4-{command} {' '.join(args)} failed ({out.returncode}): {out.stdout}{out.stderr}")
        return out.stdout

    def stop(self) -> None:
        for proc in (self.proc, self.relay):
            if proc is not None and proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGTERM)
                    proc.wait(10.0)
                except (ProcessLookupError, subprocess.TimeoutExpired):
                    try:
                        os.killpg(proc.pid, signal.SIGKILL)
                    except ProcessLookupError:
                        pass
                    proc.wait(5.0)
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None
        Path(f"/tmp/px4-sock-{self.ports.instance}").unlink(missing_ok=True)
        if self.logger_topics is not None:
            (self.rootfs / "etc" / "logging" / "logger_topics.txt").unlink(missing_ok=True)

    def __enter__(self) -> "Px4Sitl":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> int:
    """The ground-truth relay process (relay_truth), which Px4Sitl starts."""
    import argparse

    a = argparse.ArgumentParser(prog="python -m sitl_tests.px4_sitl", description=relay_truth.__doc__.split("\n")[0])
    a.add_argument("--truth-port", type=int, required=True)
    a.add_argument("--log", type=Path, required=True)
    a.add_argument("--vision-port", type=int, default=None)
    a.add_argument("--vision-noise", type=float, default=0.0)
    args = a.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    relay_truth(args.truth_port, args.log, args.vision_port, args.vision_noise, stop=stop)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
