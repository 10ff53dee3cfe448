"""The daemon between real PX4 SITL (SIH quadrotor) and real clients, judged on SIH's ground truth.

MAVSDK pilots push at walls, a corner, a ceiling and the floor for 30 s (sitl_tests.push_flights); MAVSDK's
action take-off and landing, an offboard take-off on velocity setpoints, a mission uploaded and downloaded but
refused at its start; the daemon's read-back of PX4's set-up (vision and GPS); `safer-splat identify` on an excitation flight's tlog and ULog; MAVProxy and a raw pymavlink
ground station (the autopilot found as 1:1, every parameter, mode changes), each compared with the same
client straight to PX4. Every test starts a fresh PX4 (airframe defaults). Needs a PX4 SITL build
(PX4_SITL_BUILD, README 'Real PX4 SITL'); `make test-px4` runs only these.
"""

from __future__ import annotations

import asyncio
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl_tests.px4_sitl import ENABLE_HINT, Px4Sitl, build_dir
from companion.identify.fit import fit_actuation, fit_estimate
from companion.identify.flight_log import px4_logger_topics, read_flight_log
from sitl_tests.dynamics import PROFILES
from sitl_tests.push_flights import CASES, EXCITATION, HOLD, Px4FlightVehicle, daemon_between, fly, fly_without_companion
from sitl_tests.vehicle_testing import RawClient

if build_dir() is None:
    pytest.skip(ENABLE_HINT, allow_module_level=True)  # one line in the summary, not one per test

pytestmark = [pytest.mark.px4, pytest.mark.timeout(300)]



@pytest.fixture
def px4(tmp_path):
    with Px4Sitl(build_dir(), log_path=tmp_path / "px4.log") as sitl:
        yield sitl


def _source(m) -> tuple[int, int]:
    return m.get_srcSystem(), m.get_srcComponent()


# -- pushes ---------------------------------------------------------------------------------------

@pytest.fixture(scope="module", params=list(CASES))
def pushed(request, tmp_path_factory):
    """One 30 s push of each case on a fresh PX4 SITL with `safer-splat run` as the companion."""
    work = tmp_path_factory.mktemp(request.param)
    with Px4Sitl(build_dir(), log_path=work / "px4.log") as sitl:
        return fly(CASES[request.param], Px4FlightVehicle(sitl), workdir=work / "daemon")


def test_a_pilot_pushing_for_30_s_never_touches_the_obstacle(pushed, push_report):
    push_report(pushed.line())
    assert pushed.clear() and pushed.clear_on_the_estimate(), pushed.line()


@pytest.fixture(scope="module")
def held(tmp_path_factory):
    """The same pilot holding the hover point for 30 s, nothing in the way: the reference for settling."""
    work = tmp_path_factory.mktemp("hold")
    with Px4Sitl(build_dir(), log_path=work / "px4.log") as sitl:
        return fly(HOLD, Px4FlightVehicle(sitl), workdir=work / "daemon")


def test_the_pushed_vehicle_settles_as_the_same_pilot_holds_and_does_not_oscillate(pushed, held, push_report):
    """SPEC section 8: at most max(5 cm/s, 1.5 x the same pilot's hold speed) along the obstacle's normal. The
    estimate's error (1.4-3.8 cm/s RMS per axis, sitl_tests.px4_estimate) keeps a vehicle that PX4 holds on it
    wandering at several cm/s, which is what the hold flight measures; and no limit cycle."""
    hold = held.speed_along_mps(pushed.normal_ned)
    push_report(f"{pushed.case}: settle {pushed.settle_speed_mps:.3f} m/s, the pilot's hold along its normal {hold:.3f}")
    assert pushed.settled_against_hold(held) and not pushed.oscillates(), f"hold {hold:.3f}: {pushed.line()}"


@pytest.fixture(scope="module", params=list(CASES))
def pushed_on_gps(request, tmp_path_factory):
    """The same push on PX4's default estimator set-up (GPS, barometer, magnetometer: EKF2 0.2-0.6 m off the
    truth, reporting about 0.2 m): the daemon's estimate guard keeps room for what EKF2 reports."""
    work = tmp_path_factory.mktemp(f"{request.param}_gps")
    with Px4Sitl(build_dir(), log_path=work / "px4.log", position_source="gps") as sitl:
        return fly(CASES[request.param], Px4FlightVehicle(sitl), workdir=work / "daemon")


def test_on_the_gps_estimate_a_pilot_pushing_for_30_s_never_touches_the_obstacle(pushed_on_gps, push_report):
    push_report(pushed_on_gps.line() + " [GPS]")
    assert pushed_on_gps.clear() and pushed_on_gps.clear_on_the_estimate(), pushed_on_gps.line()


@pytest.fixture(scope="module")
def held_on_gps(tmp_path_factory):
    """The same pilot's 30 s hold on the GPS set-up."""
    work = tmp_path_factory.mktemp("hold_gps")
    with Px4Sitl(build_dir(), log_path=work / "px4.log", position_source="gps") as sitl:
        return fly(HOLD, Px4FlightVehicle(sitl), workdir=work / "daemon")


def test_on_the_gps_estimate_the_pushed_vehicle_settles_as_the_same_pilot_holds(pushed_on_gps, held_on_gps,
                                                                               push_report):
    """SPEC section 8 against the same pilot's hold on the same set-up: EKF2 on GPS wanders at tenths of a m/s
    (0.2-0.6 m off the truth), and so does any vehicle PX4 holds on it."""
    hold = held_on_gps.speed_along_mps(pushed_on_gps.normal_ned)
    push_report(f"{pushed_on_gps.case} [GPS]: settle {pushed_on_gps.settle_speed_mps:.3f} m/s, the pilot's hold "
                f"along its normal {hold:.3f}")
    assert pushed_on_gps.settled_against_hold(held_on_gps), f"hold {hold:.3f}: {pushed_on_gps.line()}"


def test_without_the_companion_the_same_pilot_flies_into_the_wall(px4, push_report):
    """The sanity check: the wall is where the push goes, so the tests above could fail."""
    result = fly_without_companion(CASES["wall_0_gentle"], Px4FlightVehicle(px4), push_s=8.0)
    push_report(result.line())
    assert result.min_clearance_m < -0.2 and result.centre_reached_surface, result.line()


# -- identify ----------------------------------------------------------------------------------

def _newest_ulog(build: Path, since_s: float) -> Path:
    logs = [p for p in (build / "rootfs" / "log").glob("*/*.ulg") if p.stat().st_mtime >= since_s]
    if not logs:
        raise AssertionError(f"PX4 wrote no ULog under {build / 'rootfs' / 'log'} during the flight")
    return max(logs, key=lambda p: p.stat().st_mtime)


def test_identify_recovers_px4_sih_from_the_daemon_tlog_and_from_its_ulog(tmp_path, push_report):
    """PX4 SIH against its calibration (dead time 80 ms, lag 0.184 s horizontally and ~0 vertically, drag 1.015 /s)
    from the daemon's tlog of an excitation flight, and from PX4's ULog of the same flight with the logger set up as
    `safer-splat identify --px4-logger-topics` says (trajectory_setpoint at full rate), which also gives the estimate's
    error against SIH's truth."""
    started = time.time()
    with Px4Sitl(build_dir(), log_path=tmp_path / "px4.log", logger_topics=px4_logger_topics()) as sitl:
        fly(EXCITATION, Px4FlightVehicle(sitl), push_s=30.0, workdir=tmp_path / "daemon")
    ref = PROFILES["px4_sih"]
    ulog = read_flight_log(_newest_ulog(build_dir(), started))
    fits = {}
    for name, log in (("ULog", ulog), ("tlog", read_flight_log(tmp_path / "daemon" / "daemon.tlog"))):
        fit = fits[name] = fit_actuation(log)
        push_report(f"identify, PX4 SITL {name}: dead time {fit.dead_time_s:.3f} s, lag {fit.lag_s[0]:.3f} / "
                    f"{fit.lag_s[1]:.3f} / {fit.lag_s[2]:.3f} s, drag {fit.drag_per_s:.3f} /s, explained "
                    f"{' / '.join(f'{e:.3f}' for e in fit.explained)}")
        if name == "ULog":  # timed when PX4 takes the command
            assert fit.dead_time_s == pytest.approx(ref.latency_s, abs=0.015), name
            assert max(fit.lag_s[:2]) == pytest.approx(ref.accel_time_constant_s, rel=0.15), name
        else:  # timed when the daemon sends it: also the link and PX4's MAVLink receiver (15 ms here), which the
            # fit takes partly out of the lag (0.16 s): their sum is what it pins down
            assert -0.005 <= fit.dead_time_s - fits["ULog"].dead_time_s <= 0.025, name
            assert fit.dead_time_s + max(fit.lag_s[:2]) == pytest.approx(ref.latency_s + ref.accel_time_constant_s,
                                                                         rel=0.1), name
        assert fit.lag_s[2] < 0.06, name
        assert fit.drag_per_s == pytest.approx(ref.drag_per_s, rel=0.15), name
        assert min(fit.explained) > 0.8, name
    est = fit_estimate(ulog)
    assert est is not None and est.samples > 1000  # SIH's truth is in the ULog
    push_report(f"identify, PX4 SITL ULog estimate error: position p99 {max(est.position_p99_m):.3f} m, velocity p99 "
                f"{max(est.velocity_p99_mps):.3f} m/s, against reported sigmas {est.sigmas_p99[0]:.1f} / "
                f"{est.sigmas_p99[1]:.1f}")
    assert max(est.position_p99_m) < 0.1  # the vision feed's estimate: centimetres


# -- take-off and landing -------------------------------------------------------------------------

def _takeoff_and_land(url: str, px4: Px4Sitl, altitude_m: float) -> dict:
    """MAVSDK at `url`: set_takeoff_altitude, arm, action take-off, hold, land; what happened."""
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    async def go():
        out = {}
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(config) as drone:
            await drone.add_any_connection(url)
            system = await drone.first_autopilot(timeout_s=60.0)
            assert system is not None, f"MAVSDK found no autopilot at {url}"
            action, tele = ActionAsync(system), TelemetryAsync(system)
            await action.set_takeoff_altitude(altitude_m)
            await action.arm()
            await action.takeoff()
            wait_s = time.monotonic() + 30.0
            while time.monotonic() < wait_s and -px4.truth.latest().p_ned[2] < altitude_m - 0.15:
                await asyncio.sleep(0.1)
            await asyncio.sleep(3.0)
            out["altitude_m"] = -px4.truth.latest().p_ned[2]
            await action.land()
            wait_s = time.monotonic() + 40.0
            while time.monotonic() < wait_s and await tele.armed():
                await asyncio.sleep(0.2)
            out["armed_after_land"] = await tele.armed()
            out["final_altitude_m"] = -px4.truth.latest().p_ned[2]
        return out

    return asyncio.run(go())


def _param(px4: Px4Sitl, name: str) -> float:
    return float(re.search(rf"{name} \[[^\]]*\] : ([-0-9.]+)", px4.shell("param", "show", name)).group(1))


@pytest.mark.parametrize("source, differ", [("vision", []), ("gps", ["EKF2_DELAY_MAX", "EKF2_TAU_VEL"])])
def test_the_daemon_reads_px4s_set_up_back_and_names_what_differs(tmp_path, source, differ):
    """The harness's vision set-up is what the margins assume; PX4's defaults (the GPS set-up) fuse 200 ms back
    and filter the output over 0.25 s: both named. The tilt and thrust limits are PX4's defaults: not named."""
    with Px4Sitl(build_dir(), log_path=tmp_path / "px4.log", position_source=source) as sitl:
        with daemon_between(sitl.ports.companion_url, HOLD.map(), None) as (daemon, _):
            deadline = time.monotonic() + 30.0
            while daemon.autopilot_setup.outcome is None and time.monotonic() < deadline:
                time.sleep(0.1)
            outcome = daemon.autopilot_setup.outcome
    assert outcome is not None, "no verdict in 30 s"
    found, unread = outcome
    assert unread == [] and [f.name for f in found] == differ, outcome
    assert daemon.counters.autopilot_setup_differs == len(differ)


@pytest.mark.parametrize("through_daemon", [False, True], ids=["direct", "through_daemon"])
def test_mavsdk_action_takeoff_and_land(px4, through_daemon):
    """set_takeoff_altitude(3) + takeoff(): PX4 climbs to 3 m above home and lands, through the daemon as
    straight to PX4 (MAVSDK must see PX4, so it sets MIS_TAKEOFF_ALT and sends NAV_TAKEOFF with NaN)."""
    if through_daemon:
        with daemon_between(px4.ports.companion_url, None, None) as (_, port):
            got = _takeoff_and_land(f"udpout://127.0.0.1:{port}", px4, 3.0)
    else:
        got = _takeoff_and_land(f"udpin://127.0.0.1:{px4.ports.offboard_peer}", px4, 3.0)
    assert _param(px4, "MIS_TAKEOFF_ALT") == pytest.approx(3.0)
    assert got["altitude_m"] == pytest.approx(3.0, abs=0.3), got
    assert not got["armed_after_land"] and got["final_altitude_m"] < 0.1, got
    assert "Already higher than takeoff altitude" not in px4.log_text()


def test_offboard_takeoff_on_velocity_setpoints_through_the_daemon(px4):
    """MAVSDK's set_velocity_ned up: the daemon turns it into filtered acceleration setpoints; PX4 climbs
    and, the setpoint at zero, stays at its height."""
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    from sitl_tests.push_flights import CASES as _cases

    async def go(port):
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(config) as drone:
            await drone.add_any_connection(f"udpout://127.0.0.1:{port}")
            system = await drone.first_autopilot(timeout_s=60.0)
            action, off, tele = ActionAsync(system), OffboardAsync(system), TelemetryAsync(system)
            await action.arm()
            await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
            await off.start()
            await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, -1.0, 0.0))
            t_end = time.monotonic() + 20.0
            while time.monotonic() < t_end and -px4.truth.latest().p_ned[2] < 2.0:
                await asyncio.sleep(0.05)
            await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
            await asyncio.sleep(4.0)
            z0 = px4.truth.latest().p_ned[2]
            await asyncio.sleep(4.0)
            return z0, px4.truth.latest().p_ned[2]

    with daemon_between(px4.ports.companion_url, _cases["floor"].map(), None) as (daemon, port):
        z0, z1 = asyncio.run(go(port))
        assert daemon.counters.setpoints_filtered > 100
    assert 1.8 < -z0 < 3.0, z0  # it climbed
    assert abs(z1 - z0) < 0.15, (z0, z1)  # and holds its height on a zero velocity setpoint


def test_mavsdk_uploads_and_downloads_a_mission_through_the_daemon_and_cannot_fly_it(px4):
    """Mission transfer is relayed; flying one is refused (PX4 would fly it unfiltered): the start is denied at
    once and the vehicle stays on the ground."""
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.mission_raw import MissionItem, MissionRawAsync, MissionRawError

    lat, lon = 47.397742, 8.545594  # SIH's home (SIH_LOC_LAT0 / LON0)
    plan = [MissionItem(0, 6, mavlink.MAV_CMD_NAV_TAKEOFF, 1, 1, 0, 0, 0, float("nan"), round(lat * 1e7),
                        round(lon * 1e7), 3.0, 0),
            MissionItem(1, 6, mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, float("nan"), round((lat + 1e-4) * 1e7),
                        round(lon * 1e7), 3.0, 0)]

    async def go(port):
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(config) as drone:
            await drone.add_any_connection(f"udpout://127.0.0.1:{port}")
            system = await drone.first_autopilot(timeout_s=60.0)
            mission, action = MissionRawAsync(system), ActionAsync(system)
            await mission.upload_mission(plan)
            got = await mission.download_mission()
            await action.arm()
            t0 = time.monotonic()
            with pytest.raises(MissionRawError):
                await mission.start_mission()
            return got, time.monotonic() - t0

    with daemon_between(px4.ports.companion_url, None, None) as (daemon, port):
        got, start_s = asyncio.run(go(port))
        refused = dict(daemon.counters.refused)
    assert [(i.command, i.x, i.y) for i in got] == [(i.command, i.x, i.y) for i in plan]
    assert start_s < 2.0 and refused.get("mode_autonomous", 0) + refused.get("autonomous_command", 0) >= 1, refused
    time.sleep(2.0)
    assert -px4.truth.latest().p_ned[2] < 0.1  # it never took off into the mission


# -- ground stations ------------------------------------------------------------------------------

def _all_parameters(client: RawClient, timeout_s: float = 90.0) -> dict[str, float]:
    since = client.mark()
    client.send(lambda m: m.param_request_list_send(1, 1))
    deadline = time.monotonic() + timeout_s
    params: dict[int, tuple[str, float]] = {}
    count = None
    while time.monotonic() < deadline:
        for m in client.messages("PARAM_VALUE", since):
            if _source(m) == (1, 1) and m.param_index != 65535:  # 65535: PX4's _HASH_CHECK, not counted
                count = m.param_count
                params[m.param_index] = (m.param_id, m.param_value)
        if count is not None and len(params) >= count:
            break
        time.sleep(0.2)
    assert count is not None and len(params) == count, (count, len(params))
    return {name: value for name, value in params.values()}


def _raw_gcs_session(port: int) -> dict:
    with RawClient(port, sysid=255, compid=190) as gcs:
        first = gcs.wait_msg("HEARTBEAT", timeout_s=30)
        params = _all_parameters(gcs)
        loiter = gcs.set_mode(4, 3)  # AUTO.LOITER
        hb = gcs.wait_msg("HEARTBEAT", lambda m: _source(m) == (1, 1) and m.custom_mode == (4 << 16 | 3 << 24),
                          since=gcs.mark(), timeout_s=10)
        return {"first_heartbeat": _source(first), "params": params, "loiter_ack": (loiter.result, _source(loiter)),
                "mode_heartbeat": hb is not None}


def test_raw_pymavlink_gcs_through_the_daemon_as_straight_to_px4(px4):
    direct = _raw_gcs_session(px4.ports.gcs_px4)
    with daemon_between(px4.ports.companion_url, None, None) as (_, port):
        through = _raw_gcs_session(port)
    assert direct["first_heartbeat"] == through["first_heartbeat"] == (1, 1)
    assert through["params"].keys() == direct["params"].keys() and len(through["params"]) > 500
    assert direct["loiter_ack"] == through["loiter_ack"] == (mavlink.MAV_RESULT_ACCEPTED, (1, 1))


def test_a_protected_parameter_cannot_be_written_through_the_daemon_and_the_gcs_hears_it_failed(px4):
    """PARAM_SET COM_OF_LOSS_T = 60 from a QGC-like client: PX4 keeps its value, the client hears that value
    (a failed write, as QGC reports it); an unprotected parameter is written as straight to PX4."""
    before = _param(px4, "COM_OF_LOSS_T")
    with daemon_between(px4.ports.companion_url, None, None) as (daemon, port):
        with RawClient(port, sysid=255, compid=190) as gcs:
            gcs.wait_msg("HEARTBEAT", lambda m: _source(m) == (1, 1), timeout_s=30)
            mark = gcs.mark()
            gcs.send(lambda m: m.param_set_send(1, 1, b"COM_OF_LOSS_T", 60.0, mavlink.MAV_PARAM_TYPE_REAL32))
            heard = gcs.wait_msg("PARAM_VALUE", lambda m: m.param_id == "COM_OF_LOSS_T", since=mark, timeout_s=10)
            gcs.send(lambda m: m.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 4.0, mavlink.MAV_PARAM_TYPE_REAL32))
            gcs.wait_msg("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT", since=mark, timeout_s=10)
        refused = dict(daemon.counters.refused)
    assert heard.param_value == pytest.approx(before) and _param(px4, "COM_OF_LOSS_T") == pytest.approx(before)
    assert refused == {"protected_parameter": 1}
    assert _param(px4, "MIS_TAKEOFF_ALT") == pytest.approx(4.0)


def _mavproxy(master: str, state_dir: Path, seconds: float) -> str:
    """MAVProxy's console output over `seconds` connected to `master` (then stopped)."""
    exe = shutil.which("mavproxy.py", path=str(Path(sys.executable).parent)) or shutil.which("mavproxy.py")
    if exe is None:
        pytest.fail("mavproxy.py is not installed (make test-px4 installs it: pip install --no-deps MAVProxy)")
    state_dir.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen([sys.executable, exe, f"--master={master}", "--non-interactive", "--mav20",
                             f"--state-basedir={state_dir}"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        time.sleep(seconds)
        proc.terminate()
        out, _ = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    return out


def _mavproxy_facts(out: str) -> dict:
    detected = re.findall(r"Detected vehicle (\d+):(\d+)", out)
    received = re.findall(r"Received (\d+) parameters", out)
    return {"first_detected": tuple(map(int, detected[0])) if detected else None,
            "online": "online system 1" in out, "parameters": int(received[-1]) if received else None}


def test_mavproxy_through_the_daemon_as_straight_to_px4(px4, tmp_path):
    direct = _mavproxy_facts(_mavproxy("udpin:127.0.0.1:14550", tmp_path / "direct", 45.0))
    with daemon_between(px4.ports.companion_url, None, None) as (_, port):
        through = _mavproxy_facts(_mavproxy(f"udpout:127.0.0.1:{port}", tmp_path / "through", 45.0))
    assert direct["first_detected"] == through["first_detected"] == (1, 1), (direct, through)
    assert direct["online"] and through["online"]
    assert direct["parameters"] == through["parameters"] and through["parameters"] > 500, (direct, through)
