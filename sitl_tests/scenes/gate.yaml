# A wall 3 m north with a 1.2 m x 1.2 m gate centred at flight altitude (z = -1.5).
name: gate
spawn: [0.0, 0.0, -1.5]
primitives:
  - type: ground
    z: 0.0
    colour: [0.45, 0.45, 0.42]
    texture: {kind: checker, size_m: 0.5}
  - type: wall
    centre: [3.0, 0.0, -1.5]       # spans z in [-3, 0], y in [-2.5, 2.5]
    width: 5.0
    height: 3.0
    thickness: 0.15
    yaw_deg: 0
    holes:
      - {centre: [0.0, 0.0], size: [1.2, 1.2]}
    colour: [0.70, 0.70, 0.76]
    texture: {kind: checker, size_m: 0.3}
