# Obstacles where a forward-looking sensor never looks from the spawn point: a wall 1.5 m behind, a pole
# 1.5 m to the east, a ceiling 1.3 m above and the floor 1.5 m below; ahead (north) the space is open.
name: unseen
spawn: [0.0, 0.0, -1.5]
primitives:
  - type: ground
    z: 0.0
    colour: [0.45, 0.45, 0.42]
    texture: {kind: checker, size_m: 0.5}
  - type: box
    centre: [-1.6, 0.0, -1.5]      # south wall, its north face at x = -1.5
    size: [0.2, 6.0, 3.0]
    yaw_deg: 0
    colour: [0.75, 0.72, 0.65]
    texture: {kind: checker, size_m: 0.25}
  - type: box
    centre: [1.0, 0.0, -2.9]       # ceiling, its lower face at z = -2.8
    size: [6.0, 6.0, 0.2]
    yaw_deg: 0
    colour: [0.70, 0.70, 0.75]
    texture: {kind: checker, size_m: 0.25}
  - {type: pole, centre: [0.0, 1.5, -1.25], radius: 0.04, height: 2.5, colour: [0.95, 0.85, 0.10]}
