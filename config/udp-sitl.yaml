# Deployment: a developer laptop. The simulated vehicle (sitl_tests) or PX4 SITL on localhost over
# UDP, QGroundControl / MAVSDK on the same machine.
#
#   simulated vehicle --UDP 127.0.0.1:14540--> companion --UDP :14550--> QGC
#                                                        <--UDP :14560--  MAVSDK teleop
vehicle:
  # PX4 SITL sends its offboard link to 14540; the companion listens there on localhost only.
  url: udpin:127.0.0.1:14540

ground_stations:
  # QGroundControl listens on 14550: the companion sends to it.
  - name: qgc
    url: udpout:127.0.0.1:14550
  # A MAVSDK client connects with `udpout://127.0.0.1:14560`.
  - name: teleop
    url: udpin:127.0.0.1:14560

map:
  source: scene
  scene: room

logging:
  level: debug
