# Deployment: the companion computer on the drone, PX4 on a serial port, the GCS over WiFi (UDP).
#
#   PX4 TELEM2 (MAV_1_CONFIG = TELEM 2, SER_TEL2_BAUD = 921600, MAV_1_MODE = Onboard)
#     -- serial --> companion (this service) -- WiFi UDP :14550 --> QGroundControl / teleop
#
# Install as /etc/safer-splat/config.yaml. Keys not given here keep their defaults (config/default.yaml).
vehicle:
  # A Pixhawk on USB is /dev/ttyACM0; a TELEM port through a USB-serial adapter /dev/ttyUSB0; a
  # Jetson or Raspberry Pi UART /dev/ttyTHS1 or /dev/ttyAMA0. /dev/serial/by-id/... survives re-plugging.
  url: serial:/dev/ttyACM0:921600
  system_id: 1

ground_stations:
  # QGroundControl on the WiFi network connects to <drone IP>:14550.
  - name: wifi-gcs
    url: udpin:0.0.0.0:14550
    # Sign the WiFi link: the GCS needs the same key. QGroundControl and MAVProxy take a passphrase
    # and use its SHA-256 as the key; the key file for that passphrase is
    #   printf %s 'PASSPHRASE' | sha256sum | cut -c1-64 > /etc/safer-splat/wifi-gcs.key
    #   chmod 600 /etc/safer-splat/wifi-gcs.key
    # Then uncomment (config/default.yaml documents every signing key):
    # signing:
    #   key_file: /etc/safer-splat/wifi-gcs.key
  # The teleop / planner running on the companion itself (e.g. MAVSDK at udpin://:14541 on localhost).
  - name: local-teleop
    url: udpout:127.0.0.1:14541

map:
  # Start from a prior map trained offline and keep building online.
  source: ply
  ply_path: /var/lib/safer-splat/prior.ply

telemetry:
  tlog_path: /var/log/safer-splat/flight.tlog

companion:
  # Where MAVLink 2 signing keeps its timestamp across restarts (used once a link is signed).
  signing_timestamp_path: /var/lib/safer-splat/signing-timestamp
