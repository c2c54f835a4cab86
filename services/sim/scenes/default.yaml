# The default synthetic disaster site: the main job's recording (`sarbot demo`).
#
# A 25.5 m corridor (y from -1.2 to 1.2) with three rooms. The robot drives east along it
# for ~38 s at 0.5 m/s: past a knocked-over chair; it stops to face an open door (room A,
# 0.9 m) and then a closed one (room C); it passes a person lying on the floor, a narrow
# open doorway (room B, 0.45 m: too narrow for the 0.5 m robot) and a knocked-over locker,
# and stops 2.6 m before a standing person. Behind them are a debris pile and a partly
# collapsed ceiling that slopes down toward the robot and cuts the corridor.
# Coordinates: metres in the site frame (the robot starts at the origin facing +x).
name: default
description: corridor with rooms, two people, three doors, debris and a collapsed ceiling
seed: 20240611
variant: day
start_time: 1700000000.0
rate_hz: 10

site:
  ceiling_height: 2.6
  wall_thickness: 0.15
  origin: {latitude: 37.5665, longitude: 126.978, altitude: 38.0}

corridors:
  - {id: corridor, rect: [-1.5, -1.2, 24.0, 1.2]}
rooms:
  - {id: room-a, rect: [3.0, 1.2, 8.0, 6.0], walls: [north, east, west]}
  - {id: room-b, rect: [10.0, 1.2, 15.0, 6.0], walls: [north, east, west]}
  - {id: room-c, rect: [5.0, -6.0, 11.0, -1.2], walls: [south, east, west]}

# offset: metres from the wall's west end (corridor.north / corridor.south start at x = -1.5)
doors:
  - {id: door-a, wall: corridor.north, offset: 6.5, width: 0.9, state: open, hinge: start, opens: left}
  - {id: door-c, wall: corridor.south, offset: 9.5, width: 0.9, state: closed}
  - {id: door-b, wall: corridor.north, offset: 13.5, width: 0.45, state: open, hinge: end, opens: left}

obstacles:
  - {id: chair-1, kind: chair, center: [3.2, 0.7], size: [0.85, 0.5, 0.5], yaw_deg: 20}
  - {id: locker-1, kind: locker, center: [14.0, -0.75], size: [1.8, 0.45, 0.5], yaw_deg: 8}
  - {id: cabinet-1, kind: cabinet, center: [15.8, -0.85], size: [0.6, 0.45, 1.2]}
  - {id: desk-a, kind: desk, center: [5.8, 4.6], size: [1.4, 0.7, 0.75], yaw_deg: 75}

debris:
  - {id: pile-1, center: [18.4, -0.5], radius: 0.5, count: 6}

people:
  - {id: victim-lying, pose: lying, position: [9.6, -0.72], heading_deg: 0}
  - {id: victim-standing, pose: standing, position: [17.2, 0.5], heading_deg: 180, height: 1.72}

collapses:
  # hangs from the ceiling at x = 22.5 down to 0.35 m at x = 19: the corridor is cut
  - {id: collapse-1, rect: [19.0, -1.2, 22.5, 1.2], hinge: east, clearance: 0.35, rubble: 12}

# The robot stops in front of door A and door C and turns to face each for 1.5 s.
path:
  waypoints: [[0.0, 0.0], [5.45, 0.0], [8.45, 0.0], [11.0, 0.3], [14.6, 0.1]]
  speed: 0.5
  turn_rate_deg: 90
  looks:
    - {waypoint: 1, yaw_deg: 90, dwell_s: 1.5}
    - {waypoint: 2, yaw_deg: -90, dwell_s: 1.5}
  dwell_s: 2.0

robot: {width: 0.5, height: 0.65}
