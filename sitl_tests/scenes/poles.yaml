# Thin poles (2-3 cm radius), the obstacles a depth sensor and a splat map find hardest.
name: poles
spawn: [-1.0, 0.0, -1.5]
primitives:
  - type: ground
    z: 0.0
    colour: [0.45, 0.45, 0.42]
    texture: {kind: checker, size_m: 0.5}
  - {type: pole, centre: [1.0, 0.3, -1.25], radius: 0.020, height: 2.5, colour: [0.95, 0.85, 0.10]}
  - {type: pole, centre: [1.8, -0.6, -1.25], radius: 0.015, height: 2.5, colour: [0.90, 0.20, 0.20]}
  - {type: pole, centre: [2.5, 0.8, -1.25], radius: 0.025, height: 2.5, colour: [0.20, 0.80, 0.30]}
  - {type: pole, centre: [3.0, -0.1, -1.25], radius: 0.030, height: 2.5, colour: [0.95, 0.95, 0.95]}
  - {type: pole, centre: [3.8, 0.5, -1.25], radius: 0.020, height: 2.5, colour: [0.20, 0.30, 0.90]}
