# A single textured wall 3 m north of the spawn point: the simplest "fly straight at it" scene.
name: wall
spawn: [0.0, 0.0, -1.5]
primitives:
  - type: ground
    z: 0.0
    colour: [0.45, 0.45, 0.42]
    texture: {kind: checker, size_m: 0.5}
  - type: box
    centre: [3.1, 0.0, -1.5]       # north face at x = 3.0
    size: [0.2, 6.0, 3.0]
    yaw_deg: 0
    colour: [0.75, 0.72, 0.65]
    texture: {kind: checker, size_m: 0.25}
