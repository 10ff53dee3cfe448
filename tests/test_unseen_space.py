"""The unseen-space guard (companion.control.unseen_space): its verdicts per mode, the filter's map it composes, the
record it reads, the creep it asks the control core for, and the daemon's take-off column and messages."""

import math
import os

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.control.core import ControlCore
from companion.control.safety_state import SafetyStateMachine
from companion.control.speed_governor import SpeedGovernor
from companion.control.state_intake import StateIntake
from companion.control.unseen_space import INSIDE, NO_RECORD, OFF, OUTSIDE, UnseenSpace
from filter import EllipsoidSet, FilterConfig, SafetyFilter
from mapping.free_space import FreeSpace, record_path, save

from .test_control import GAINS, accel, odometry


def cube_record(half_m: float = 1.0, centre=(0.0, 0.0, -1.5)) -> FreeSpace:
    """Observed free space: a cube of 2 half_m around centre."""
    fs = FreeSpace(0.1)
    g = np.arange(-half_m + 0.05, half_m, 0.1)
    fs.mark(np.stack(np.meshgrid(g, g, g), axis=-1).reshape(-1, 3) + np.asarray(centre))
    return fs


def guard(mode: str, record=None, expect_record: bool = True) -> UnseenSpace:
    g = UnseenSpace(mode, 0.3, 0.35, 5.0, expect_record)
    g.record = record
    return g


def test_verdicts_per_mode_and_the_speed_limit_each_asks_for():
    p, still = np.array([0.0, 0.0, -1.5]), np.zeros(3)
    assert guard("block", None, expect_record=False).state(p, still) is NO_RECORD  # no sensor, no saved record
    assert guard("block", None).state(p, still) is OUTSIDE  # a sensor, and no keyframe yet
    assert guard("block", FreeSpace(0.1)).state(p, still) is OUTSIDE
    rec = cube_record()
    assert guard("block", rec).state(p, still) is INSIDE
    assert guard("block", rec).state(p + [1.5, 0, 0], still) is OUTSIDE
    assert guard("ignore", rec).state(p + [1.5, 0, 0], still) is OFF
    # limit_speed looks where the vehicle would stop: rho + v^2 / (2 a) ahead (0.35 + 0.4 m at 2 m/s)
    ls = guard("limit_speed", rec)
    assert ls.state(p + [0.2, 0, 0], np.array([2.0, 0, 0])) is INSIDE  # stops at 0.95 < 1
    assert ls.state(p + [0.4, 0, 0], np.array([2.0, 0, 0])) is OUTSIDE  # would stop at 1.15
    assert ls.state(p + [0.4, 0, 0], np.array([-2.0, 0, 0])) is INSIDE  # heading back in
    assert [guard("block").speed_limit_mps(s) for s in (INSIDE, OUTSIDE, NO_RECORD, OFF)] == [math.inf, 0.3,
                                                                                                 math.inf, math.inf]


def test_block_adds_the_frontier_as_discs_and_the_other_modes_leave_the_map_alone():
    rec = cube_record(0.5)
    splats = EllipsoidSet(np.array([[3.0, 0, -1.5]]), np.array([[1.0, 0, 0, 0]]), np.array([[0.1, 0.1, 0.1]]))
    composed = guard("block", rec).compose(splats)
    assert len(composed) == 1 + 6 * 10 * 10 and guard("block", rec).frontier_size() == 600
    np.testing.assert_array_equal(composed.means[0], splats.means[0])
    rot, axes = composed.principal_frames()
    np.testing.assert_allclose(axes[1:], np.tile([0.1 / math.sqrt(2), 0.1 / math.sqrt(2), 0.01], (600, 1)))
    np.testing.assert_allclose(np.linalg.det(rot), 1.0)
    for mode in ("limit_speed", "ignore"):
        assert guard(mode, rec).compose(splats) is splats and guard(mode, rec).frontier_size() == 0
    assert guard("block", None).compose(splats) is splats


def test_a_new_record_file_is_taken_once_and_an_unreadable_one_leaves_the_last(tmp_path):
    path = str(tmp_path / "live.free.npz")
    g = guard("block")
    assert not g.refresh(path)  # not written yet
    save(cube_record(0.5), path)
    assert g.refresh(path) and len(g.record) == 1000
    assert not g.refresh(path)  # unchanged: not read again
    with open(path, "wb") as f:
        f.write(b"torn")
    assert not g.refresh(path)
    assert len(g.record) == 1000 and g.load_errors == 1 and "live.free.npz" in g.last_error


def test_a_column_is_marked_in_a_copy_swapped_in_whole_and_needs_a_record():
    g = guard("block")
    assert not g.mark_column(np.zeros(3), 0.5, 3.0) and g.record is None
    old = g.record = cube_record(0.5, centre=(5.0, 5.0, -1.5))
    assert g.mark_column(np.zeros(3), 0.5, 3.0)
    assert g.record is not old and len(old) == 1000  # the control thread's copy is never changed in place
    assert g.record.contains(np.array([[0.0, 0.0, -2.9], [0.0, 0.0, -0.1]])).all()
    assert len(g.record) > len(old) and g.record.contains(np.array([[5.0, 5.0, -1.5]])).all()


def _core(unseen):
    core = ControlCore(SafetyFilter(EllipsoidSet.empty(), FilterConfig()), SafetyStateMachine(0.5, 0.2, 1.5),
                       StateIntake(), GAINS, governor=SpeedGovernor(2.0, 0.3, 5.0, 2.0, 0.3), unseen=unseen)
    core.map_ready = True
    return core


@pytest.mark.parametrize("mode, creeps", [("block", True), ("ignore", False)])
def test_outside_observed_space_the_demand_is_held_to_the_creep_speed(mode, creeps):
    """No keyframe yet (an empty record, a sensor configured): a pilot pushing at 3 m/s^2 for 3 s reaches
    the creep speed and no more; with the guard ignored, 9 m/s."""
    core = _core(guard(mode, FreeSpace(0.1)))
    p, v, dt = np.array([0.0, 0.0, -1.5]), np.zeros(3), 0.02
    for k in range(150):
        core.intake.update(odometry(p, v), k * dt)
        cmd, why = core.on_setpoint(accel((3.0, 0.0, 0.0)), k * dt)
        assert why == "" and cmd.u_ned is not None
        p, v = p + v * dt + 0.5 * cmd.u_ned * dt * dt, v + cmd.u_ned * dt
    speed = float(np.linalg.norm(v))
    assert (speed < 0.3 + 0.05) if creeps else (speed > 8.0)
    assert core.unseen_state is (OUTSIDE if creeps else OFF)


def _daemon_with_a_prior_record(tmp_path):
    from companion.config import config_from_dict
    from companion.daemon import Daemon
    from mapping.ply import write_ply

    from .test_worker import _splats

    ply = str(tmp_path / "site.ply")
    write_ply(ply, _splats(np.array([[5.0, 0.0, -1.0]])))
    save(cube_record(1.0, (0.0, 0.0, -1.0)), record_path(ply))
    cfg = config_from_dict({"vehicle": {"url": "udpin:127.0.0.1:14983"},
                            "ground_stations": [{"name": "gcs", "url": "udpin:127.0.0.1:14982"}],
                            "map": {"source": "ply", "ply_path": ply}})
    from companion.perception.map_source import load_map

    return Daemon(cfg, load_map("ply", ply_path=ply))


def test_a_prior_maps_record_guards_without_a_sensor_and_arming_on_the_ground_frees_the_take_off_column(tmp_path):
    from companion.daemon import VEHICLE
    from companion.link.frames import FrameSplitter
    from sitl_tests.vehicle_testing import wait_until

    daemon = _daemon_with_a_prior_record(tmp_path)
    assert daemon.unseen.record is not None and daemon.safety_filter.map_size == 1 + 6 * 20 * 20
    sent = []
    daemon._send_own = lambda msg, name: sent.append(msg)

    def frame(msg):
        return FrameSplitter().feed(msg.pack(mavlink.MAVLink(None, srcSystem=1, srcComponent=1)), final=True)[0]

    daemon._intercept(frame(odometry((0.0, 0.0, -0.05), (0, 0, 0))), VEHICLE)  # on the pad, inside the cube
    assert daemon._unseen_state() is INSIDE
    assert [m.text for m in sent if m.get_type() == "STATUSTEXT"] == ["SafeSplat: inside observed space"]
    high = np.array([[0.0, 0.0, -2.9]])  # 2.85 m above the pad: above the cube
    assert not daemon.unseen.record.contains(high).any()
    armed = mavlink.MAVLink_heartbeat_message(2, 12, mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 0, 3, 3)
    before = daemon.safety_filter.map_size
    daemon._intercept(frame(armed), VEHICLE)
    assert daemon.vehicle_armed and daemon.unseen.record.contains(high).all()
    wait_until(lambda: daemon.safety_filter.map_size != before, timeout_s=10)  # rebuilt with the column's frontier
    daemon._intercept(frame(odometry((0.0, 0.0, -3.5), (0, 0, 0))), VEHICLE)  # above the column
    assert daemon._unseen_state() is OUTSIDE
    assert sent[-1].get_type() == "STATUSTEXT" and sent[-1].text == "SafeSplat: unobserved space, creeping"
    assert daemon.counters_snapshot()["unseen_space"]["state"] == "outside"


def test_a_prior_map_without_a_record_is_flown_unguarded_and_says_so(tmp_path):
    from companion.daemon import VEHICLE
    from companion.link.frames import FrameSplitter

    daemon = _daemon_with_a_prior_record(tmp_path)
    os.unlink(record_path(str(tmp_path / "site.ply")))
    daemon = type(daemon)(daemon.cfg, None)
    assert daemon.unseen.record is None and not daemon.unseen.expect_record
    sent = []
    daemon._send_own = lambda msg, name: sent.append(msg)
    msg = odometry((0.0, 0.0, -1.0), (0, 0, 0)).pack(mavlink.MAVLink(None, srcSystem=1, srcComponent=1))
    daemon._intercept(FrameSplitter().feed(msg, final=True)[0], VEHICLE)
    assert daemon._unseen_state() is NO_RECORD
    assert [m.text for m in sent] == ["SafeSplat: unseen space not guarded, no record"]
