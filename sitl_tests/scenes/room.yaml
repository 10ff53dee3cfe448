# A closed room 6 m x 5 m x 3 m (interior x in [-3, 3], y in [-2.5, 2.5], z in [-3, 0]) with
# clutter: two boxes (one yawed), a pillar, a pole and a hanging sphere (lamp).
name: room
spawn: [-2.0, 0.0, -1.5]
primitives:
  - type: ground
    z: 0.0
    colour: [0.50, 0.42, 0.35]
    texture: {kind: checker, size_m: 0.5}
  - {type: box, centre: [3.1, 0.0, -1.5], size: [0.2, 5.4, 3.0], colour: [0.80, 0.78, 0.72], texture: checker}
  - {type: box, centre: [-3.1, 0.0, -1.5], size: [0.2, 5.4, 3.0], colour: [0.72, 0.78, 0.80], texture: checker}
  - {type: box, centre: [0.0, 2.6, -1.5], size: [6.0, 0.2, 3.0], colour: [0.78, 0.80, 0.72], texture: checker}
  - {type: box, centre: [0.0, -2.6, -1.5], size: [6.0, 0.2, 3.0], colour: [0.80, 0.72, 0.78], texture: checker}
  - {type: box, centre: [0.0, 0.0, -3.1], size: [6.4, 5.4, 0.2], colour: [0.90, 0.90, 0.90]}
  - {type: box, centre: [1.5, 1.2, -0.5], size: [0.8, 0.6, 1.0], yaw_deg: 30, colour: [0.60, 0.40, 0.25], texture: checker}
  - {type: box, centre: [-0.5, -1.6, -0.4], size: [1.2, 0.7, 0.8], colour: [0.30, 0.45, 0.60], texture: checker}
  - {type: cylinder, centre: [0.8, -0.4, -1.5], radius: 0.2, height: 3.0, colour: [0.65, 0.65, 0.65], texture: stripes}
  - {type: pole, centre: [-0.8, 1.0, -1.5], radius: 0.02, height: 3.0, colour: [0.95, 0.85, 0.10]}
  - {type: sphere, centre: [2.0, -1.5, -2.4], radius: 0.25, colour: [0.95, 0.95, 0.80]}
