# Paper 000, Table 2: "the ceiling inside the building collapsed".
# The default site with a second, larger ceiling collapse over the middle of the corridor:
# a slab hanging from the north wall down to 0.3 m on the south side, rubble under it and
# a person lying half under the rubble; the robot drives under the high side of the slab.
# Beyond it the floor has a hole.
extends: default.yaml
name: collapsed-ceiling
description: default site with a ceiling collapse over the corridor, a buried person and a hole

obstacles:
  - {id: chair-1, kind: chair, center: [3.2, 0.7], size: [0.85, 0.5, 0.5], yaw_deg: 20}
  - {id: cabinet-1, kind: cabinet, center: [15.9, 0.95], size: [0.6, 0.45, 1.2]}
  - {id: desk-a, kind: desk, center: [5.8, 4.6], size: [1.4, 0.7, 0.75], yaw_deg: 75}

people:
  - {id: victim-buried, pose: lying, position: [15.2, -0.75], heading_deg: 0}
  - {id: victim-standing, pose: standing, position: [17.2, 0.5], heading_deg: 180, height: 1.72}

collapses:
  - {id: collapse-1, rect: [11.5, -1.2, 14.5, 1.2], hinge: north, clearance: 0.3, rubble: 12}
  - {id: collapse-2, rect: [19.0, -1.2, 22.5, 1.2], hinge: east, clearance: 0.35, rubble: 12}

holes:
  - {id: hole-1, rect: [17.6, -1.0, 18.4, -0.3], depth: 3.0}

path:
  waypoints: [[0.0, 0.0], [5.45, 0.0], [8.45, 0.0], [11.0, 0.45], [15.5, 0.45]]
