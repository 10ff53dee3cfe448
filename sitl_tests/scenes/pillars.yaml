# A field of vertical pillars (cylinders) between the spawn point and x = 5 m.
name: pillars
spawn: [-1.0, 0.0, -1.5]
primitives:
  - type: ground
    z: 0.0
    colour: [0.45, 0.45, 0.42]
    texture: {kind: checker, size_m: 0.5}
  - {type: cylinder, centre: [1.0, 0.0, -1.25], radius: 0.20, height: 2.5, colour: [0.70, 0.70, 0.70], texture: stripes}
  - {type: cylinder, centre: [2.0, -1.0, -1.25], radius: 0.25, height: 2.5, colour: [0.80, 0.55, 0.40], texture: stripes}
  - {type: cylinder, centre: [2.2, 1.1, -1.25], radius: 0.15, height: 2.5, colour: [0.40, 0.60, 0.80], texture: stripes}
  - {type: cylinder, centre: [3.3, 0.2, -1.25], radius: 0.30, height: 2.5, colour: [0.60, 0.75, 0.45], texture: stripes}
  - {type: cylinder, centre: [4.2, -1.4, -1.25], radius: 0.20, height: 2.5, colour: [0.85, 0.80, 0.40], texture: stripes}
  - {type: cylinder, centre: [4.5, 1.3, -1.25], radius: 0.20, height: 2.5, colour: [0.70, 0.45, 0.70], texture: stripes}
