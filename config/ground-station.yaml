# Deployment: the service on a ground-station PC beside the GCS, not on the drone. The vehicle link is
# the telemetry radio on a USB port (SiK radio at 57600 baud); QGroundControl and the teleop run on
# the same PC and talk to the companion over localhost. The filter runs on the PC against the map,
# so the radio link's latency is inside the loop: keep the safety margin and braking generous.
#
#   drone PX4 TELEM1 ~~radio~~ /dev/ttyUSB0 -- companion (this PC) -- UDP localhost --> QGC, teleop
vehicle:
  url: serial:/dev/ttyUSB0:57600
  system_id: 1

ground_stations:
  - name: qgc
    url: udpout:127.0.0.1:14550
  - name: teleop
    url: udpin:127.0.0.1:14560

filter:
  # Radio latency (~50-100 ms) is inside the loop: a larger buffer and a softer approach.
  epsilon_m: 0.2
  alpha: 2.0
  beta: 2.0

control:
  # Odometry arrives over the radio at lower rate and with gaps.
  odometry_timeout_s: 0.5
  setpoint_timeout_s: 1.0

map:
  # The drone's camera stream does not fit through the radio: fly against a prior map.
  source: ply
  ply_path: /var/lib/safer-splat/prior.ply

telemetry:
  # The radio's bandwidth is small.
  rate_hz: 1.0
  tlog_path: /var/log/safer-splat/ground.tlog
