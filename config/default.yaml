# SAFER-Splat companion: every configuration key, with its default.
#
# Loading this file gives exactly the built-in defaults (a test checks it), and its keys are exactly
# the keys the daemon accepts (a test checks that too): an unknown or misspelt key is an error, never
# ignored. Check a file with:   safer-splat check-config FILE
# Installed path on the drone:   /etc/safer-splat/config.yaml
#
# Frames: MAVLink MAV_FRAME_LOCAL_NED (x north, y east, z down). Units are in the key names:
# _m metres, _s seconds, _hz per second, _mps2 m/s^2, _per_s 1/s.
#
# Link URLs (pymavlink notation):
#   udpin:HOST:PORT       listen on HOST:PORT (0.0.0.0 = every interface) and answer whoever sends
#   udpout:HOST:PORT      send to HOST:PORT
#   tcp:HOST:PORT         connect to a TCP server at HOST:PORT
#   serial:/dev/DEV:BAUD  a serial port (vehicle only); BAUD one of 9600 19200 38400 57600 115200
#                         230400 460800 500000 576000 921600 1000000 1500000 2000000 3000000
# IPv6 hosts go in brackets: udpin:[::]:14550.

# The autopilot (PX4).
vehicle:
  # Link to PX4. PX4 SITL's offboard API port is 14540; on hardware use the serial port PX4's
  # MAVLink instance is configured on (e.g. serial:/dev/ttyACM0:921600 for USB, TELEM2 at 921600).
  url: udpin:0.0.0.0:14540
  # MAVLink system id of the vehicle (PX4 MAV_SYS_ID), 1..255. The companion uses the same one.
  system_id: 1
  # Component id of the autopilot, 1..255 (MAV_COMP_ID_AUTOPILOT1 = 1).
  autopilot_component_id: 1
  # MAVLink 2 signing on the vehicle link: the same keys as a ground station's signing below. Leave it
  # off for a wire on the drone (TELEM2 to the companion); with a key, PX4 must sign with the same one
  # (or every vehicle frame is refused: no odometry, the daemon brakes and never reports READY).
  signing:
    # The 32-byte key as 64 hex characters in quotes, or null.
    key_hex: null
    # Or a file holding the key (64 hex characters, or 32 raw bytes), not readable by every user.
    key_file: null
    # Or a passphrase, in quotes, turned into the key with SHA-256 as QGroundControl and MAVProxy do.
    passphrase: null
    # Link id of the frames the daemon signs on this link, 0..255.
    link_id: 200
    # Messages accepted without a signature: a list of RADIO_STATUS, RADIO (or [] for none).
    accept_unsigned: [RADIO_STATUS]

# Ground stations / teleop clients (QGroundControl, MAVProxy, MAVSDK). At least one; every message
# from the vehicle is relayed to each of them and theirs to the vehicle (through the filter).
ground_stations:
  - # Unique name of this link in logs and statistics: 1-32 characters of A-Z a-z 0-9 _ -.
    name: gcs
    # udpin, udpout or tcp (see above). QGroundControl listens on 14550: with udpin here, QGC
    # connects to the companion's address on this port.
    url: udpin:0.0.0.0:14550
    # MAVLink 2 signing of this link (mavlink.io/en/guide/message_signing.html). Off unless exactly one
    # of key_hex, key_file, passphrase is set; the GCS must then sign with the same key. On a signed
    # link, a frame without a valid signature, or with a timestamp not newer than the last one of its
    # stream (a replay), is dropped before anything else looks at it (it never moves the vehicle) and
    # counted per link (`safer-splat status`). Everything the daemon sends here is signed: its own
    # messages, and the vehicle's traffic when the vehicle link is unsigned; frames that arrive signed
    # with this same key (end-to-end signing with PX4) keep their own signature. See the README,
    # "MAVLink 2 signing", for the combinations of signed and unsigned links.
    signing:
      # The 32-byte key as 64 hex characters in quotes (e.g. from `openssl rand -hex 32`), or null.
      key_hex: null
      # Or a file holding the key (64 hex characters, or 32 raw bytes): readable by the service, never
      # by every user (chmod 600), e.g. /etc/safer-splat/gcs.key. Checked by check-config.
      key_file: null
      # Or a passphrase, in quotes: the key is its SHA-256, as QGroundControl and MAVProxy
      # (`signing setup PASSPHRASE`) derive it. A long random one: captured frames allow offline guessing.
      passphrase: null
      # Link id in the signature of the frames the daemon signs on this link, 0..255. Choose one the
      # autopilot does not sign with itself (PX4 uses its MAVLink instance number, 0..3).
      link_id: 200
      # Messages accepted without a signature: a list of RADIO_STATUS, RADIO (telemetry radios inject
      # them unsigned; neither can command the vehicle), or [] for none.
      accept_unsigned: [RADIO_STATUS]

# This daemon as a MAVLink component (same system id as the vehicle).
companion:
  # Component id, 1..255, not the autopilot's. 191 = MAV_COMP_ID_ONBOARD_COMPUTER.
  component_id: 191
  # Rate of the companion's HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER), Hz, in (0, 10].
  heartbeat_hz: 1.0
  # File in which MAVLink 2 signing reserves its timestamps ahead of use, so they never go back after
  # a restart even when the clock is wrong (no RTC, no NTP yet), or null (the wall clock alone; a
  # warning at start when a link is signed). On the drone: /var/lib/safer-splat/signing-timestamp.
  signing_timestamp_path: null

# The CBF safety filter (filter.FilterConfig). Defaults are for indoor multirotor flight at 1-3 m/s.
filter:
  # Robot sphere radius r, m, >= 0.
  robot_radius_m: 0.25
  # Safety buffer eps added to the radius (or to every robot semi-axis), m, >= 0.
  epsilon_m: 0.05
  # CBF gain alpha of the double-integrator barrier, 1/s, > 0.
  alpha: 3.0
  # CBF gain beta, 1/s, > 0. With alpha = beta = 3 braking starts about 1 m before a wall at 2 m/s.
  beta: 3.0
  # Per-axis acceleration box |u_i| <= limit, m/s^2, > 0. Keep at or below what PX4 can deliver.
  accel_limit_mps2: 5.0
  # safer_splat (ellipsoids, certified pruning), full (every ellipsoid every step; reference cost),
  # ball (bounding sphere per ellipsoid), means (ellipsoid centres as points).
  variant: safer_splat
  # Robot as an ellipsoid: 3 semi-axes in m, all > 0 (replaces the sphere), or null for the sphere.
  robot_semi_axes_m: null
  # Orientation of the robot ellipsoid in NED as a quaternion w, x, y, z (non-zero; normalised).
  robot_rotation_wxyz: [1.0, 0.0, 0.0, 0.0]
  # k of the filter's own braking command u = -k v when it cannot decide, 1/s, > 0; null = alpha + beta.
  brake_gain_per_s: null
  # Weight of the squared slacks in the infeasible-QP fallback, > 0.
  slack_penalty: 1.0e+6
  # Active-set rounds before falling back to the static candidate set, integer >= 1.
  max_refinements: 25
  # Most-violated rows added to the active set per round, integer >= 1.
  rows_per_round: 64
  # Candidate ellipsoids evaluated at a time, integer >= 1.
  eval_batch: 1024
  # Ellipsoids below this opacity are ignored, in [0, 1] (0 keeps every ellipsoid).
  min_opacity: 0.0
  # Closing speed allowed beyond the stopping bound before full braking takes over, m/s, > 0.
  stop_speed_tolerance_mps: 0.1
  # Inside the barrier (carried in by a tracking error, or a surface mapped close by): true pushes the
  # vehicle back out, as the paper's Eq. (11) does, except from the surface it rests on (a level flat
  # splat below it, or any surface whose normal is within 60 deg of up: a landed vehicle stays put
  # until the pilot climbs); false only forbids closing in, everywhere. true or false.
  recover_inside_barrier: true
  # The most acceleration the push-out asks for just inside the barrier, m/s^2, > 0.
  push_out_limit_mps2: 1.0
  # Bound on the vehicle's acceleration error left after the disturbance estimate (control.disturbance_*),
  # m/s^2, in [0, accel_limit_mps2]: the barrier keeps tracking_error / (alpha beta) more room, the
  # standoff a constant error that large would carry a held vehicle in by. 0.45 holds PX4 SITL's.
  tracking_error_mps2: 0.45
  # Bounds on the error of the state estimate the daemon filters on (PX4's EKF2 output): position, m, and
  # velocity, m/s, each in [0, 1]. The barrier keeps estimate_error + (alpha + beta) / (alpha beta) x
  # velocity error more room: what errors that large would carry a held vehicle in by. The EKF's own
  # covariance is no bound (PX4 SITL's said 3 mm). 0 trusts the estimate: PX4 SITL with a VIO and EKF2 set
  # up for it (README, 'Real PX4 SITL': 20 ms fusion horizon, EKF2_TAU_VEL 0.1) was within 3 cm and 4 cm/s
  # RMS and needed none. With EKF2's default 200 ms horizon it was 8 cm and 0.1 m/s RMS off, an error that
  # follows the vehicle's own accelerations: 0.02 and 0.06 here still let the corner push touch (-2 to -3
  # cm); set EKF2 up for the VIO instead.
  estimate_error_m: 0.0
  # (see estimate_error_m)
  estimate_velocity_error_mps: 0.0
  # A filter step that has not decided within this time brakes instead, s, > 0 (.inf: no budget).
  time_budget_s: 0.02
  # The infeasible fallback's slack QP takes at most this many rows (the most violated), integer >= 1.
  slack_max_rows: 128
  # Never through a thin surface: remember which side of each nearby flat splat's plane the vehicle was on
  # while clearly outside its barrier; a vehicle whose centre is found past that plane inside the barrier
  # (carried there by a gust or an error; Eq. (11) would push it on through) brakes and is pushed back to
  # its side at push_out_limit_mps2. The record starts empty with every map. true or false.
  remember_sides: true

# The control loop.
control:
  # true: setpoints are filtered and the policy below applies. false: the daemon only relays
  # (every setpoint passes unfiltered; for bench tests without a map, never for flight).
  enabled: true
  # Rate of the safety tick that re-filters the latest setpoint against the latest state, Hz,
  # in [50, 1000], so a slow setpoint stream cannot carry the vehicle past the barrier.
  safety_tick_hz: 50
  # Odometry older than this is stale: braking setpoints (u = -k v) and a STATUSTEXT. s, in
  # (0, 5], at least two safety ticks.
  odometry_timeout_s: 0.2
  # No GCS setpoint for this long means the stream stopped: brake to hover. s, in (0, 10].
  setpoint_timeout_s: 0.5
  # How long to brake to hover after the setpoint stream stopped before going silent, so that
  # PX4's offboard-loss failsafe (COM_OF_LOSS_T, COM_OBL_RC_ACT) takes over. s, in [0, 30].
  brake_hover_s: 1.5
  # k of the braking command u = -k v used on stale odometry and when braking to hover, 1/s, in (0, 100].
  brake_gain_per_s: 2.0
  # Velocity setpoints become u = k (v_sp - v) + c v - d (c: actuation_drag_per_s; d: the disturbance
  # estimate below), then filtered. 1/s, in (0, 100].
  velocity_tracking_gain_per_s: 2.0
  # Position setpoints become a velocity demand k (p_sp - p), then tracked as above. 1/s, in (0, 100].
  position_tracking_gain_per_s: 1.0
  # What the vehicle does with an acceleration setpoint (filter.actuation): it starts after the dead
  # time, follows through a first-order lag (horizontal, vertical) and drag slows it. The filter decides
  # on the state its command will meet (the state estimate propagated over the dead time with the
  # commands already sent). Defaults: PX4 SITL with its SIH quadrotor (python -m
  # sitl_tests.px4_calibration); identify them for your vehicle; all 0: the paper's double integrator.
  # Dead time, s, in [0, 1].
  actuation_dead_time_s: 0.08
  # Lag of the horizontal axes (PX4 tilts the thrust: the attitude loop), s, in [0, 2].
  actuation_lag_s: 0.18
  # Lag of the vertical axis (the thrust itself), s, in [0, 2].
  actuation_lag_z_s: 0.0
  # Linear drag on the velocity, 1/s, in [0, 10].
  actuation_drag_per_s: 1.0
  # Age of the state estimate when its ODOMETRY arrives (estimator delay and transport), s, in [0, 0.5].
  odometry_latency_s: 0.012
  # The vehicle's extra acceleration (PX4's hover-thrust error, attitude trim, drift) estimated from its
  # velocity, s, in [0, 60] (0: off). A sample every odometry message over the last 0.3 s, blended with
  # weight 0.3 / this: the estimate follows within this x (odometry interval / 0.3 s), 67 ms at 50 Hz
  # (filter/actuation.py). The velocity tracking law cancels it; the model watch judges what it leaves.
  disturbance_time_constant_s: 1.0
  # The bound of the estimate per axis, m/s^2, in [0, 5].
  disturbance_limit_mps2: 1.0
  # The filter's rows, its prediction and lookahead take the estimate's steady part (wind, a thrust or
  # trim error): the estimate low-passed with this time constant, s, in [0, 60] (0: the estimate itself),
  # plus whatever of the estimate lies more than the band below off it.
  disturbance_barrier_time_constant_s: 5.0
  # So they are never more than this band off the estimate, m/s^2, in [0, 5] (0: the estimate itself): a
  # gust larger than the band reaches them at once, less the band, and the estimate's scatter within it
  # (its velocity noise, the vehicle's response to the filter's own commands, which kept it moving at a
  # ceiling or a floor) stays out of the filter's loop. The band is the tracking error's share
  # (filter.tracking_error_mps2).
  disturbance_barrier_band_mps2: 0.2
  # With online mapping (a sensors: source), hold the pilot's speed to what the map's lag L allows:
  # a surface first seen reveal_distance_m ahead must reach the filter before the vehicle needs
  # more than the acceleration limit to stop short of it, v L + v^2 / (2 a) <= D - (r + eps).
  # L is the time from a keyframe's capture to the filter holding it (the last one's, or the age of
  # the oldest one still on its way). A demand within the limit passes unchanged; above it, it is
  # changed along the velocity only. The filter's guarantee does not depend on it. true / false.
  speed_governor: true
  # D: the nearest distance at which a surface can first come into view (the ToF's reliable range,
  # or the edge of an occluder the vehicle flies round), m, in (0, 50].
  reveal_distance_m: 2.0
  # gamma of the speed barrier -2 v.u >= -gamma (v_lim^2 - |v|^2): how fast a speed above a falling
  # limit is brought down to it, 1/s, in (0, 100].
  speed_governor_gain_per_s: 2.0
  # The limit never falls below this (the vehicle can always creep, e.g. before the first map or
  # with the mapping worker down), m/s, in (0, 10].
  min_speed_limit_mps: 0.3

# What happens to each message that can move the vehicle while control.enabled is true.
# convert: turned into an acceleration demand by the tracking law above, then filtered.
# refuse: dropped and counted (the sender gets a refusal where MAVLink has one: COMMAND_ACK DENIED,
#   answered in the name of the component the command was for, as a GCS accepts no other).
# pass: forwarded unfiltered: the filter cannot protect the vehicle from it.
policy:
  # SET_POSITION_TARGET_LOCAL_NED with velocity fields: convert or refuse.
  velocity_setpoints: convert
  # SET_POSITION_TARGET_LOCAL_NED with position fields: convert or refuse.
  position_setpoints: convert
  # SET_POSITION_TARGET_GLOBAL_INT: convert or refuse. convert: the position is projected into the
  # local frame about the vehicle's GPS_GLOBAL_ORIGIN (the daemon asks PX4 for it and for HOME_POSITION),
  # then tracked and filtered like a local position setpoint; refused while the origin (or, for
  # altitude above home, home) is unknown, and always for terrain-relative altitude.
  global_setpoints: convert
  # SET_ATTITUDE_TARGET: refuse or pass.
  attitude_targets: refuse
  # MANUAL_CONTROL (joystick through the GCS): refuse or pass.
  manual_control: refuse
  # RC_CHANNELS_OVERRIDE: refuse or pass.
  rc_override: refuse
  # The rows below are in the table of companion/control/gcs_policy.py (python -m companion.control.gcs_policy prints it);
  # whatever it has no row for is refused.
  # Goto commands PX4 flies unfiltered: DO_REPOSITION, OVERRIDE_GOTO, NAV_WAYPOINT, DO_CHANGE_ALTITUDE,
  # DO_ORBIT, NAV_LOITER_*, DO_FOLLOW*: refuse or pass.
  reposition_commands: refuse
  # PX4 flying a path of its own: MISSION_START, NAV_RETURN_TO_LAUNCH, DO_LAND_START, DO_AUTOTUNE_ENABLE,
  # ..., and the modes AUTO.MISSION, AUTO.RTL, follow-target, precision landing, external modes: refuse or pass.
  autonomous_flight: refuse
  # Switching to a stick mode (MANUAL, ALTCTL, POSCTL, STABILIZED, ACRO) from a ground station: it leaves the
  # filter. The RC transmitter's own mode switch does not pass through the daemon. refuse or pass.
  manual_modes: refuse
  # PX4's own land, take-off and hold: NAV_LAND, NAV_TAKEOFF, DO_PAUSE_CONTINUE pause, and the modes
  # AUTO.LAND, AUTO.TAKEOFF, AUTO.LOITER: pass or refuse.
  land_and_takeoff_commands: pass
  # The operator's emergency stops: DO_FLIGHTTERMINATION and the forced disarm (COMPONENT_ARM_DISARM with
  # 21196). They stop the motors and move nothing towards anything; pass or refuse.
  emergency_commands: pass
  # GPS_RTCM_DATA / GPS_INJECT_DATA (RTK corrections): pass or refuse.
  rtk_corrections: pass

# The map the filter starts from.
map:
  # scene: the map of a built-in simulation scene (map.scene); ply: a 3DGS PLY prior map
  # (map.ply_path); none: start empty and build the map online from the sensors.
  # The default is for the simulated loopback: a real vehicle needs ply or none.
  source: scene
  # Built-in scene name (sitl_tests/scenes/<name>.yaml): gate, pillars, poles, room, wall.
  scene: room
  # 3DGS PLY file, required when source is ply; null otherwise.
  ply_path: null
  # Factor on every Gaussian's semi-axes (1.0 = 1 sigma, as in the paper), in (0, 10].
  confidence_scale: 1.0

# The online map: a worker process (torch, the optimiser) seeds and refines a Gaussian Splatting
# map from the sensors (section sensors) and publishes snapshots the filter swaps in without waiting.
# Runs only when a sensor source is configured. With map.source ply, that map is the worker's prior.
mapping:
  # Run the worker when a sensor source is configured (false: the map never grows).
  enabled: true
  # Most Gaussians a snapshot holds, 1000..20000000; the shared memory for it (104 bytes x capacity
  # x 3 slots) is reserved at start: 1000000 -> 312 MB of /dev/shm.
  capacity: 1000000
  # Snapshots per second at most, in (0, 50]; each costs the daemon an index build (~0.1 s at 300K).
  publish_max_hz: 2.0
  # Optimiser iterations per refinement call of the worker, 0..10000 (a new keyframe restarts the
  # count of calls). Refinement runs only while no keyframe waits, and a keyframe that arrives is
  # taken between two iterations, so the size of a call does not delay seeding.
  refine_iterations: 3
  # Also refine each keyframe's camera pose with the map (the paper's SplatBridge does), within 5 cm
  # and 2 deg of the odometry pose and pulled back towards it. The filter flies in the odometry
  # frame either way. Measured (python -m sitl_tests.pose_refinement) on the room survey with
  # keyframe poses 2 cm / 1 deg off: held-out PSNR +1.4 dB after 600 iterations over 12 keyframes
  # (~50 per keyframe), no gain at ~12 per keyframe (about what a keyframe gets in flight): off.
  refine_keyframe_poses: false
  # Torch threads of the worker, 1..64: on a 2-core computer keep 1, the other core is the daemon's.
  torch_threads: 1
  # Niceness added to the worker process, 0..19, so the control loop wins the CPU.
  nice: 10
  # 3DGS PLY the map is saved to on shutdown, or null. On the drone: /var/lib/safer-splat/map.ply.
  save_path: null

# Space no sensor has observed (companion/control/unseen_space.py). The mapping worker records the space each
# depth ray passed through (and the ball the vehicle fills at each keyframe, and a column above the
# take-off point); it is saved beside the map (map.ply -> map.free.npz) and read with a PLY prior map.
unseen_space:
  # block: the boundary of observed space is a barrier like a wall, and outside observed space (before
  # the first keyframe) the speed is held to creep_speed_mps; limit_speed: no barrier, the speed is held
  # to creep_speed_mps whenever the vehicle or the point it would stop at is outside observed space;
  # ignore: not used. Without a depth sensor and without a saved record (a built-in scene, a PLY saved
  # without one) the guard cannot apply: the daemon says so at start.
  mode: block
  # Speed limit outside observed space, m/s, in (0, 5].
  creep_speed_mps: 0.3
  # Where the vehicle starts (the first keyframe, or any keyframe taken outside observed space) the
  # ball of this radius around it counts as observed, m, 0..10 (raised to the filter's robot radius
  # with its margins plus 1.5 voxels): a forward sensor's view starts at a point, and a vehicle must
  # be able to fly out of where it stands into what it sees. The pilot answers for that clearance.
  start_clearance_m: 1.0
  # When the vehicle arms on the ground, this column above it (m, 0..50, start_clearance_m across)
  # counts as observed: the take-off climbs where a forward sensor cannot look.
  takeoff_column_m: 3.0
  # Edge of the record's voxels, m, 0.02..1.
  voxel_m: 0.1
  # A depth return frees its ray up to here, m (the sensor's reliable range), 0.2..50.
  max_range_m: 4.0
  # A pixel without a return frees its ray up to here, m (0: nothing; a ToF without a return may have
  # seen nothing within its range, or a dark or absorbing surface close by), 0..50.
  no_return_free_m: 0.0

# The room the barrier keeps for the state estimate's error, from the uncertainty the vehicle reports with it
# (companion.control.estimate_guard): ODOMETRY's position and velocity variances, ESTIMATOR_STATUS's position
# accuracy. The robot is inflated by sigmas x (the largest position sigma + (alpha + beta) / (alpha beta) x
# the largest velocity sigma), never less than filter.estimate_error_m / estimate_velocity_error_mps keep; in
# the air that margin never shrinks until the vehicle has landed. An estimator's sigma is optimistic: PX4 SITL's
# EKF2 on GPS reported 0.21 m and 0.10 m/s while it was up to 0.57 m and 0.76 m/s off the truth (README, 'Your
# vehicle', says how to measure yours).
estimate:
  # Standard deviations of the reported uncertainty the barrier keeps room for, in (0, 10].
  sigmas: 3.0
  # A margin beyond this is an estimate too poor for the map: the margin is kept and the speed is held to
  # creep_speed_mps (until landed). m, in (0, 10].
  max_margin_m: 0.5
  # The speed an uncertain or unreported estimate allows, m/s, in (0, 5].
  creep_speed_mps: 0.3
  # A vehicle that reports no uncertainty (NaN covariances, no ESTIMATOR_STATUS): creep (held to the creep
  # speed; the filter's estimate_* keys are the only margin) or configured (those keys are trusted at full
  # speed: for an estimate whose error was measured and configured there).
  unreported: creep
  # A report older than this is not used (the estimate is then unreported), s, in (0, 60].
  report_timeout_s: 3.0
  # The velocity the daemon decides on is the estimate's corrected to move with the estimate's own position
  # (companion.control.consistent_velocity): EKF2 on GPS moves its position by corrections its velocity does
  # not show (0.4 m/s apart for seconds on PX4 SITL). The time constant of that correction, s, in [0, 10]
  # (0: off, the velocity as reported).
  velocity_consistency_s: 0.4

# In flight, the vehicle against the actuation model the filter assumes (control.actuation_*;
# companion.control.model_watch): the acceleration the model and the disturbance estimate do not explain,
# its noise share taken out, over a window; when it exceeds filter.tracking_error_mps2 for a whole window
# the watch latches until the daemon restarts: widen_margin_m more room, the speed held to speed_limit_mps,
# one STATUSTEXT, counted. It also flies a rival model, the configured one with slower_lag_s more lag, on the
# same commands and measurements, and latches the same way when over compare_window_s the rival explains the
# flight better, and not by chance (the mean difference of their squared residuals 4 standard errors above
# zero): a vehicle slower than configured.
model_watch:
  # true or false.
  enabled: true
  # The window, s, in [0.5, 60].
  window_s: 2.0
  # Room added once latched, m, in [0, 5].
  widen_margin_m: 0.2
  # The speed allowed once latched, m/s, in (0, 10].
  speed_limit_mps: 1.0
  # The rival's extra lag on every axis, s, in [0, 2] (0: no rival).
  slower_lag_s: 0.3
  # The window the two models are compared over, s, in [1, 120].
  compare_window_s: 10.0

# PX4's set-up the filter counts on, read back at start and after each autopilot reboot, never written
# (companion.control.autopilot_setup): the tilt and thrust limits against filter.accel_limit_mps2 (a vehicle
# PX4 lets tilt less, or climb or descend slower, cannot brake as planned), the offboard-loss timeout and
# EKF2's horizon and output filter against the bounds below. Each difference is said once (STATUSTEXT
# warning), logged and counted; the filter runs on regardless.
autopilot:
  # true or false.
  check_setup: true
  # COM_OF_LOSS_T at most this, s, in [0, 60] (0: not checked): how long PX4 flies a silent companion's
  # last setpoint.
  max_offboard_loss_s: 1.0
  # EKF2_DELAY_MAX at most this, ms, in [0, 1000] (0: not checked): the estimate margins were measured
  # with EKF2 set up for the VIO (filter.estimate_error_m).
  max_ekf2_delay_ms: 20.0
  # EKF2_TAU_VEL at most this, s, in [0, 10] (0: not checked).
  max_ekf2_tau_vel_s: 0.1

# Telemetry to the ground stations.
telemetry:
  # Rate of NAMED_VALUE_FLOAT (h_min, intervention size, map size, map age), Hz, in (0, 50].
  rate_hz: 4.0
  # MAVLink telemetry log (.tlog) of every message, or null for none. On the drone use
  # /var/log/safer-splat/flight.tlog (the service may only write there and in /var/lib/safer-splat).
  tlog_path: null
  # JSON file the daemon rewrites every 10 s with its counters (per link, relay, refusals, safety state),
  # or null for none; `safer-splat status FILE` prints it. On the drone: /var/lib/safer-splat/status.json.
  status_path: null

logging:
  # JSON-lines log level on stdout (journald): debug, info, warning or error.
  level: info

# Sensor intake: the camera and ToF images the map is built from, matched to the odometry by time.
# Without any source the map is only what it starts from (map.source). The geometry the filter needs
# comes from the ToF depth alone: without a camera, or while it delivers nothing, keyframes are made
# from depth only (mapped grey, refined on depth only), so protection never depends on the camera.
# If the depth source stops delivering, the map stops growing; if only the camera stops, the map
# keeps growing without colour. Either way the filter keeps protecting against what is mapped and
# the daemon says so (STATUSTEXT "... stream stopped: map not growing" / "... depth only, no colour").
sensors:
  # The RGB camera, read through OpenCV (cv2.VideoCapture) in a thread of its own.
  camera:
    # null (no camera: depth-only keyframes, a grey map, unless the depth stream carries RGB frames);
    # a device index 0..63 as a number (0 = /dev/video0); a video file (replayed at its frame rate,
    # then from the start again); an rtsp:// or http(s):// URL; or a GStreamer pipeline ending in
    # appsink (needs an OpenCV built with GStreamer). Images are stamped on arrival.
    source: null
    # Exposure-to-arrival latency subtracted from the arrival time, s, in [0, 1]. Measure it per camera.
    latency_s: 0.0
    # Wait before reopening the camera after a failure or the end of the stream, s, in [0.01, 60].
    reconnect_s: 1.0
    # Pinhole intrinsics and extrinsic of the camera. The default: 320 x 240, 90 deg horizontal field
    # of view, looking straight ahead from the body origin (the simulator's camera).
    mount:
      # Image width in pixels, 1..8192 (images of another size are refused and counted).
      width: 320
      # Image height in pixels, 1..8192.
      height: 240
      # Focal length along x (columns), pixels, > 0.
      fx: 160.0
      # Focal length along y (rows), pixels, > 0.
      fy: 160.0
      # Principal point column, pixels (pixel centres at integers, OpenCV), in [-0.5, width - 0.5].
      cx: 159.5
      # Principal point row, pixels, in [-0.5, height - 0.5].
      cy: 119.5
      # Body (FRD) to camera (OpenCV: x right, y down, z forward) rotation, 3 rows:
      # v_cam = R_body_to_cam @ v_body. Orthonormal with determinant +1.
      R_body_to_cam: [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]
      # Optical centre in the body frame (FRD), m.
      t_cam_in_body_m: [0.0, 0.0, 0.0]
  # The ToF depth camera, through the sensor frame stream (README, "Sensor frame stream"): the
  # simulator's sensor server or a bridge for a real ToF camera. It may carry RGB frames too.
  depth:
    # tcp:HOST:PORT of the sender (the daemon connects and reconnects), or null (no depth: keyframes
    # need depth, so a camera alone makes none and the map does not grow; the daemon warns at start).
    stream: null
    # Wait before reconnecting after the stream failed or ended, s, in [0.01, 60].
    reconnect_s: 1.0
    # Pinhole intrinsics and extrinsic of the ToF camera, as for the camera. The default: 224 x 172,
    # 100 deg horizontal field of view, looking straight ahead from the body origin (the simulator's ToF).
    mount:
      # Image width in pixels, 1..8192.
      width: 224
      # Image height in pixels, 1..8192.
      height: 172
      # Focal length along x, pixels, > 0.
      fx: 93.97915869185536
      # Focal length along y, pixels, > 0.
      fy: 93.97915869185536
      # Principal point column, pixels, in [-0.5, width - 0.5].
      cx: 111.5
      # Principal point row, pixels, in [-0.5, height - 0.5].
      cy: 85.5
      # Body (FRD) to ToF (OpenCV axes) rotation, 3 rows, orthonormal with determinant +1.
      R_body_to_cam: [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]
      # Optical centre of the ToF in the body frame (FRD), m.
      t_cam_in_body_m: [0.0, 0.0, 0.0]
  # A recording in the TUM RGB-D layout to replay instead of live sensors (camera.source and
  # depth.stream must then be null), or null. Its poses replace the odometry for mapping, and its
  # intrinsics.yaml the mounts (without one, as in the TUM benchmark, camera.mount gives the intrinsics).
  replay_dir: null
  # Replay speed, a multiple of real time, in [0, 100]; 0 = as fast as the mapper takes them.
  replay_rate: 1.0
  # A depth frame is paired with the RGB frame nearest in time, at most this far apart, s, in (0, 0.5].
  # A depth frame without a partner becomes a depth-only keyframe (geometry, no colour), except while
  # other depth frames are finding partners (one did within stale_timeout_s): it is then dropped and
  # counted as unpaired, since a paired frame is a frame or two away.
  pairing_tolerance_s: 0.02
  # Longest a depth frame waits for its RGB partner, its pose (odometry after it) or the clock offset
  # before it is used as it is or dropped (counted), s, in (0, 5].
  frame_wait_s: 0.2
  # Poses are interpolated between odometry samples at most this far apart (a longer gap: no pose,
  # the frame is dropped and counted), s, in (0, 1].
  pose_max_gap_s: 0.1
  # Odometry samples kept for the lookup, 2..100000 (512 = 10 s at 50 Hz).
  pose_history_size: 512
  # Frames stamped by the companion's clock are dropped while the companion-to-vehicle clock offset
  # is less certain than this, s, in (0, 1].
  max_clock_error_s: 0.01
  # Period of the daemon's MAVLink TIMESYNC requests to the vehicle (clock offset), s, in [0.05, 60].
  timesync_interval_s: 1.0
  # TIMESYNC answers with a longer round trip are not used, s, in (0, 1].
  timesync_max_rtt_s: 0.05
  # Without TIMESYNC answers the offset comes from ODOMETRY stamps, assuming the quickest ODOMETRY
  # takes at most this long from the estimator to the companion, s, in (0, 1].
  odometry_latency_s: 0.02
  # A source with no frame for this long is stale and the daemon says so: a stale depth source stops
  # the map from growing; with the camera stale, keyframes are depth-only. Also: depth frames wait for
  # an RGB partner only while an RGB frame came within this time (or, before the first one, since the
  # start), and are made depth-only keyframes once none found a partner for this long. s, in (0, 60].
  stale_timeout_s: 1.0
  # Keyframe selection (which paired frames the mapper gets).
  keyframes:
    # A frame this far (m, > 0) from the last keyframe's position is a keyframe.
    translation_m: 0.3
    # A frame turned this much (deg, in (0, 180]) from the last keyframe's attitude is a keyframe.
    rotation_deg: 15.0
    # A frame this long (s, > 0) after the last keyframe is one even without motion.
    interval_s: 1.0
    # Never two keyframes closer than this, s, >= 0 and <= interval_s.
    min_interval_s: 0.1
