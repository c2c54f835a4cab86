# A dark and smoky basement, written down before any victim logic was tuned on it.
# One low corridor (ceiling 2.2 m) with no rooms: a boiler, a shelf and barrels along the
# walls, a person lying half under a debris pile (the pile covers the legs), and a person
# standing at the far end. The scene is dark by default (variant night) and its smoke is
# denser than the default site's when run as variant smoke.
# Ground truth: two people: victim-half-buried (8.2, -0.7) lying along x with the pile
# over the east half, victim-far (13.8, 0.45) standing, 1.7 m.
name: basement
description: low dark basement, a person half under debris, a person standing at the end
seed: 20240917
variant: night
start_time: 1700100000.0
rate_hz: 10

site:
  ceiling_height: 2.2
  wall_thickness: 0.2

corridors:
  - {id: basement, rect: [-1.0, -1.5, 16.0, 1.5]}

obstacles:
  - {id: boiler, kind: boiler, center: [3.0, 1.0], size: [0.9, 0.9, 1.6]}
  - {id: shelf, kind: shelf, center: [5.5, -1.2], size: [1.6, 0.4, 1.8]}
  - {id: barrel-1, kind: barrel, center: [10.6, 1.15], size: [0.6, 0.6, 0.9]}
  - {id: barrel-2, kind: barrel, center: [11.3, 1.15], size: [0.6, 0.6, 0.9]}

debris:
  - {id: pile-legs, center: [8.8, -0.7], radius: 0.45, count: 8, size: [0.2, 0.5]}

people:
  - {id: victim-half-buried, pose: lying, position: [8.2, -0.7], heading_deg: 180}
  - {id: victim-far, pose: standing, position: [13.8, 0.45], heading_deg: 180, height: 1.7}

path:
  waypoints: [[0.0, 0.0], [6.0, 0.45], [11.2, 0.45]]
  speed: 0.5
  turn_rate_deg: 90
  dwell_s: 2.0

conditions:
  smoke: {extinction: 0.9, airlight: 0.7, lidar_spurious_prob: 0.12}

robot: {width: 0.5, height: 0.65}
