# Paper 000, Table 2: "multiple overlapping atypical obstacles due to the collapse".
# The default site with furniture knocked over onto each other (crossed lockers, a desk
# and a chair tipped into one another) and three piles of overlapping, tilted debris.
extends: default.yaml
name: overlapping-obstacles
description: default site with overlapping knocked-over furniture and debris piles

obstacles:
  - {id: chair-1, kind: chair, center: [3.2, 0.7], size: [0.85, 0.5, 0.5], yaw_deg: 20}
  - {id: desk-1, kind: desk, center: [3.6, -0.72], size: [1.2, 0.6, 0.75], yaw_deg: 4, roll_deg: 20}
  - {id: chair-2, kind: chair, center: [4.1, -0.62], size: [0.5, 0.5, 0.85], yaw_deg: 40, pitch_deg: 30}
  - {id: locker-1, kind: locker, center: [14.0, -0.75], size: [1.8, 0.45, 0.5], yaw_deg: 8}
  - {id: locker-2, kind: locker, center: [13.9, -0.72], size: [1.6, 0.45, 0.5], yaw_deg: -12, roll_deg: 10}
  - {id: cabinet-1, kind: cabinet, center: [15.8, -0.85], size: [0.6, 0.45, 1.2]}
  - {id: desk-a, kind: desk, center: [5.8, 4.6], size: [1.4, 0.7, 0.75], yaw_deg: 75}

debris:
  - {id: pile-1, center: [18.4, -0.5], radius: 0.5, count: 6}
  - {id: pile-2, center: [6.9, 0.72], radius: 0.3, count: 7, size: [0.2, 0.5]}
  - {id: pile-3, center: [12.4, -0.72], radius: 0.3, count: 6, size: [0.2, 0.5]}
