"""MAVSDK-Python (the real library) as the ground station, through the daemon, against the simulated vehicle.

MAVSDK connects to the daemon's GCS port (not the vehicle's), must find the autopilot behind it, get
its telemetry, arm, fly offboard acceleration setpoints straight at the `wall` scene and stop; the
ground truth judges: no collision on any physics tick. A second GCS endpoint (a raw pymavlink client)
gets the same vehicle stream, each message once.
"""

from __future__ import annotations

import asyncio
import json
import time

import numpy as np
import pytest

mavsdk = pytest.importorskip("mavsdk.asyncio")

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import AccelerationNed, OffboardAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402

from sitl_tests.ground_truth import read_log  # noqa: E402
from sitl_tests.test_daemon_failures import rig  # noqa: E402
from sitl_tests.vehicle_testing import RawClient  # noqa: E402
from sitl_tests.vehicle_testing import arm_and_start_offboard  # noqa: E402
from sitl_tests.vehicle_testing import async_wait_for as wait_for  # noqa: E402

pytestmark = pytest.mark.timeout(150)

PUSH_MPS2 = 2.5  # straight north, at the wall face 3 m ahead
PUSH_S = 4.0  # sim seconds of pushing


async def _first(agen, timeout_s: float = 30.0, what: str = "stream"):
    async def get():
        async for item in agen:
            return item

    try:
        return await asyncio.wait_for(get(), timeout_s)
    except asyncio.TimeoutError:
        raise AssertionError(f"timed out waiting for the first {what}") from None


def _ned(pv) -> np.ndarray:
    return np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m])


async def _fly(vehicle, daemon, port: int) -> dict:
    out: dict = {"position_pairs": [], "heartbeats": []}
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as drone:
        await drone.add_any_connection(f"udpout://127.0.0.1:{port}")
        system = await drone.first_autopilot(timeout_s=30.0)
        assert system is not None, "MAVSDK did not find the autopilot behind the daemon"
        tele, action, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        direct = MavlinkDirectAsync(system)

        async def collect_heartbeats():
            async for m in direct.subscribe_message("HEARTBEAT"):
                out["heartbeats"].append((time.monotonic(), m.system_id, m.component_id, m.fields_json))

        hb_task = asyncio.create_task(collect_heartbeats())
        try:
            # Telemetry streams through the daemon.
            pv = await _first(tele.subscribe_position_velocity_ned(), what="position_velocity_ned")
            assert np.allclose(_ned(pv), vehicle.truth().p_ned, atol=0.1)
            mode = await _first(tele.subscribe_flight_mode(), what="flight_mode")
            assert mode == FlightMode.HOLD

            await arm_and_start_offboard(action, off, tele)
            assert vehicle.truth().mode == "OFFBOARD"

            t_end = vehicle.truth().t_s + PUSH_S
            while vehicle.truth().t_s < t_end:
                await off.set_acceleration_ned(AccelerationNed(PUSH_MPS2, 0.0, 0.0))
                pv = await tele.position_velocity_ned()
                out["position_pairs"].append((_ned(pv), vehicle.truth().p_ned))
                await asyncio.sleep(0.05)
            out["filtered_during_push"] = daemon.counters.setpoints_filtered
            out["modified_during_push"] = daemon.counters.setpoints_modified

            await off.stop()

            async def in_hold():
                return await tele.flight_mode() == FlightMode.HOLD
            await wait_for(in_hold, what="hold after offboard stop")

            async def settled():
                return np.linalg.norm(vehicle.truth().v_ned) < 0.05
            await wait_for(settled, what="hovering in hold")
            await asyncio.sleep(0.3)  # a few telemetry periods at rest
            pv = await tele.position_velocity_ned()
            out["final"] = (_ned(pv), vehicle.truth().p_ned)
        finally:
            hb_task.cancel()
            try:
                await hb_task
            except asyncio.CancelledError:
                pass
    return out


def _no_duplicates(msgs, src) -> tuple[int, int]:
    """(messages from src, duplicates): a duplicate is the same frame again (same seq and bytes) among
    the next few messages from that source, i.e. the relay sent one frame twice on this endpoint."""
    seen = [m for m in msgs if (m.get_srcSystem(), m.get_srcComponent()) == src]
    dups = 0
    for i, m in enumerate(seen):
        for other in seen[i + 1:i + 8]:
            if other.get_seq() == m.get_seq() and other.get_msgbuf() == m.get_msgbuf():
                dups += 1
    return len(seen), dups


def test_mavsdk_through_the_daemon_pushes_at_the_wall_without_collision(tmp_path):
    with rig(tmp_path, gcs=("gcs", "gcs2")) as (vehicle, daemon, ports), RawClient(ports["gcs2"]) as raw:
        raw.wait_msg("ATTITUDE", timeout_s=30)
        out = asyncio.run(_fly(vehicle, daemon, ports["gcs"]))
        t1_sim = vehicle.truth().t_s
        assert out["filtered_during_push"] > 30  # MAVSDK's setpoints went through the filter
        assert out["modified_during_push"] > 10  # and the filter had to step in at the wall
        assert vehicle.counters().get("setpoint_wrong_target", 0) == 0
        raw_msgs = list(raw._msgs)

    # Ground truth: no collision on any physics tick, and the pilot did get close to the face at 3 m.
    log = read_log(tmp_path / "truth.csv")
    clearance = log["clearance_m"]
    assert np.isfinite(clearance).mean() > 0.99
    assert np.nanmin(clearance) >= 0.0
    assert log["x_m"].max() > 2.0
    assert "OFFBOARD" in set(log["mode"])

    # MAVSDK's position is the truth (no sensor noise or latency configured), roughly while flying...
    errs = [np.linalg.norm(r - t) for r, t in out["position_pairs"]]
    assert len(errs) > 20 and max(errs) < 0.35, max(errs)
    # ... and closely at rest.
    reported, truth = out["final"]
    assert np.allclose(reported, truth, atol=0.02), (reported, truth)

    # Two GCS endpoints, each gets the vehicle's stream once. Raw client: sequence numbers per source.
    n_hb = sum(1 for m in raw_msgs if m.get_type() == "HEARTBEAT"
               and (m.get_srcSystem(), m.get_srcComponent()) == (1, 1))
    assert n_hb >= 3
    for src in ((1, 1), (1, 191)):
        n, dups = _no_duplicates(raw_msgs, src)
        assert n > 0 and dups == 0, (src, n, dups)
    raw_hb = [m for m in raw_msgs if m.get_type() == "HEARTBEAT" and (m.get_srcSystem(), m.get_srcComponent()) == (1, 1)]
    seqs = [m.get_seq() for m in raw_hb]
    assert all(a != b for a, b in zip(seqs, seqs[1:])), seqs
    # The vehicle sends HEARTBEAT at 1 Hz of its own clock: more than that on one endpoint is a copy.
    assert len(raw_hb) <= t1_sim + 2  # at most one per second of the vehicle's whole life
    # MAVSDK endpoint: HEARTBEATs from the autopilot, at most one per vehicle second.
    hbs = [(t, f) for t, s, c, f in out["heartbeats"] if (s, c) == (1, 1)]
    assert len(hbs) >= 3
    span_s = hbs[-1][0] - hbs[0][0]
    assert len(hbs) <= span_s * 1.0 + 2, (len(hbs), span_s)
    assert all(json.loads(f)["autopilot"] in (12, "MAV_AUTOPILOT_PX4") for _, f in hbs)


REPOSITION_COUNTER = "command_192"  # what the vehicle counts for MAV_CMD_DO_REPOSITION


async def _goto_results(port: int, attempts: int) -> list[tuple[object, float]]:
    """(ActionResult, seconds) of `attempts` MAVSDK goto_location calls (MAV_CMD_DO_REPOSITION, which the
    daemon refuses by default)."""
    from mavsdk.asyncio.plugins.action import ActionError

    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    out = []
    async with Mavsdk(config) as drone:
        await drone.add_any_connection(f"udpout://127.0.0.1:{port}")
        system = await drone.first_autopilot(timeout_s=30.0)
        assert system is not None, "MAVSDK did not find the autopilot behind the daemon"
        action = ActionAsync(system)
        for _ in range(attempts):
            t0 = time.monotonic()
            try:
                await action.goto_location(47.3977, 8.5456, 500.0, 0.0)
                out.append(("SUCCESS", time.monotonic() - t0))
            except ActionError as exc:
                out.append((exc.result, time.monotonic() - t0))
    return out


def test_mavsdk_gets_a_prompt_denied_for_a_command_the_daemon_refuses(tmp_path, monkeypatch):
    # MAVSDK matches an ack to its command by the ack's source: it must come from the component the
    # command was sent to (mavlink_command_sender.cpp, receive_command_ack).
    from mavsdk.asyncio.plugins.action import ActionResult

    with rig(tmp_path) as (vehicle, daemon, ports):
        results = asyncio.run(_goto_results(ports["gcs"], attempts=2))
        assert [r for r, _ in results] == [ActionResult.COMMAND_DENIED] * 2, results
        assert max(s for _, s in results) < 1.0, results  # the ack, not MAVSDK's retries and timeout
        assert daemon.counters.refused.get("reposition_command", 0) >= 2
        assert vehicle.counters().get(REPOSITION_COUNTER, 0) == 0

        # Why the ack carries the autopilot's ids: the same refusal answered from 191 is ignored by
        # MAVSDK, which retries and gives up with a timeout.
        monkeypatch.setattr(type(daemon), "answering_identity", lambda self, frame: (1, 191))
        results = asyncio.run(_goto_results(ports["gcs"], attempts=1))
        assert [r for r, _ in results] == [ActionResult.TIMEOUT], results
        assert vehicle.counters().get(REPOSITION_COUNTER, 0) == 0
