"""The control room's settings: the control loop, the ground-station policy table, the unseen-space guard
(config sections control, policy, unseen_space)."""

from __future__ import annotations

from typing import Literal

from companion.service.settings import Bool, Real, num, section


@section
class ControlConfig:
    """The control loop: safety tick, stale-input timeouts, braking, setpoint tracking, the actuation the
    filter decides on (filter.actuation), the disturbance estimate and the speed governor
    (companion.control.speed_governor); config/default.yaml says what each key does."""

    enabled: Bool = True
    safety_tick_hz: Real = num(50.0, 50.0, 1000.0, unit="Hz; the filter must run at >= 50 Hz")
    odometry_timeout_s: Real = num(0.2, 0.0, 5.0, lo_open=True, unit="s")
    setpoint_timeout_s: Real = num(0.5, 0.0, 10.0, lo_open=True, unit="s")
    brake_hover_s: Real = num(1.5, 0.0, 30.0, unit="s")
    brake_gain_per_s: Real = num(2.0, 0.0, 100.0, lo_open=True, unit="1/s")
    velocity_tracking_gain_per_s: Real = num(2.0, 0.0, 100.0, lo_open=True, unit="1/s")
    position_tracking_gain_per_s: Real = num(1.0, 0.0, 100.0, lo_open=True, unit="1/s")
    actuation_dead_time_s: Real = num(0.08, 0.0, 1.0, unit="s")
    actuation_lag_s: Real = num(0.18, 0.0, 2.0, unit="s")
    actuation_lag_z_s: Real = num(0.0, 0.0, 2.0, unit="s")
    actuation_drag_per_s: Real = num(1.0, 0.0, 10.0, unit="1/s")
    odometry_latency_s: Real = num(0.012, 0.0, 0.5, unit="s")
    disturbance_time_constant_s: Real = num(1.0, 0.0, 60.0, unit="s")
    disturbance_limit_mps2: Real = num(1.0, 0.0, 5.0, unit="m/s^2")
    disturbance_barrier_time_constant_s: Real = num(5.0, 0.0, 60.0, unit="s")
    disturbance_barrier_band_mps2: Real = num(0.2, 0.0, 5.0, unit="m/s^2")
    speed_governor: Bool = True
    reveal_distance_m: Real = num(2.0, 0.0, 50.0, lo_open=True, unit="m")
    speed_governor_gain_per_s: Real = num(2.0, 0.0, 100.0, lo_open=True, unit="1/s")
    min_speed_limit_mps: Real = num(0.3, 0.0, 10.0, lo_open=True, unit="m/s")


Convert = Literal["convert", "refuse"]
Refuse = Literal["refuse", "pass"]
Pass = Literal["pass", "refuse"]


@section
class PolicyConfig:
    """The configurable rows of the ground-station policy table (companion.control.gcs_policy), while the
    filter is enabled. convert: turned into an acceleration demand by the tracking law, then filtered;
    refuse: dropped (and counted); pass: forwarded unfiltered (the filter cannot protect against it).
    Global setpoints are converted about the vehicle's GPS_GLOBAL_ORIGIN (companion.control.global_frame)."""

    velocity_setpoints: Convert = "convert"
    position_setpoints: Convert = "convert"
    global_setpoints: Convert = "convert"
    attitude_targets: Refuse = "refuse"
    manual_control: Refuse = "refuse"
    rc_override: Refuse = "refuse"
    reposition_commands: Refuse = "refuse"
    autonomous_flight: Refuse = "refuse"
    manual_modes: Refuse = "refuse"
    land_and_takeoff_commands: Pass = "pass"
    emergency_commands: Pass = "pass"
    rtk_corrections: Pass = "pass"


@section
class UnseenSpaceConfig:
    """Space the sensors never observed (companion.control.unseen_space): block, limit_speed or ignore."""

    mode: Literal["block", "limit_speed", "ignore"] = "block"
    creep_speed_mps: Real = num(0.3, 0.0, 5.0, lo_open=True, unit="m/s")
    start_clearance_m: Real = num(1.0, 0.0, 10.0, unit="m")
    takeoff_column_m: Real = num(3.0, 0.0, 50.0, unit="m")
    voxel_m: Real = num(0.1, 0.02, 1.0, unit="m")
    max_range_m: Real = num(4.0, 0.2, 50.0, unit="m")
    no_return_free_m: Real = num(0.0, 0.0, 50.0, unit="m")


@section
class EstimateConfig:
    """The room the barrier keeps for the state estimate's error, from the uncertainty the vehicle reports
    (companion.control.estimate_guard)."""

    sigmas: Real = num(3.0, 0.0, 10.0, lo_open=True, unit="standard deviations")
    max_margin_m: Real = num(0.5, 0.0, 10.0, lo_open=True, unit="m")
    creep_speed_mps: Real = num(0.3, 0.0, 5.0, lo_open=True, unit="m/s")
    unreported: Literal["creep", "configured"] = "creep"
    report_timeout_s: Real = num(3.0, 0.0, 60.0, lo_open=True, unit="s")
    velocity_consistency_s: Real = num(0.4, 0.0, 10.0, unit="s")


@section
class ModelWatchConfig:
    """In flight, the vehicle against its actuation model (companion.control.model_watch)."""

    enabled: Bool = True
    window_s: Real = num(2.0, 0.5, 60.0, unit="s")
    widen_margin_m: Real = num(0.2, 0.0, 5.0, unit="m")
    speed_limit_mps: Real = num(1.0, 0.0, 10.0, lo_open=True, unit="m/s")
    slower_lag_s: Real = num(0.3, 0.0, 2.0, unit="s")
    compare_window_s: Real = num(10.0, 1.0, 120.0, unit="s")


@section
class AutopilotConfig:
    """The autopilot's set-up the daemon reads back and checks (companion.control.autopilot_setup); 0: not
    checked."""

    check_setup: Bool = True
    max_offboard_loss_s: Real = num(1.0, 0.0, 60.0, unit="s; 0: not checked")
    max_ekf2_delay_ms: Real = num(20.0, 0.0, 1000.0, unit="ms; 0: not checked")
    max_ekf2_tau_vel_s: Real = num(0.1, 0.0, 10.0, unit="s; 0: not checked")
