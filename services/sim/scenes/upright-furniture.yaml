# Person-sized furniture standing upright, written down before any victim logic was tuned
# on it. The default site with two coat racks (one alone near the start, one 0.7 m beside
# a standing person), an upright locker where the default has its cabinet, and an upright
# cabinet in the far corner; none of them is a person. The knocked-over locker is gone.
# Ground truth: two people: victim-lying (9.6, -0.72) lying, victim-by-rack (12.6, -0.55)
# standing, 1.65 m; every victim reported near a coat rack, the locker or the cabinet is
# a false victim.
extends: default.yaml
name: upright-furniture
description: default site with coat racks, an upright locker and a cabinet beside people

obstacles:
  - {id: chair-1, kind: chair, center: [3.2, 0.7], size: [0.85, 0.5, 0.5], yaw_deg: 20}
  - {id: coat-rack-1, kind: coat_rack, center: [4.6, -0.9], size: [0.4, 0.4, 1.75]}
  - {id: coat-rack-2, kind: coat_rack, center: [13.3, -0.85], size: [0.4, 0.4, 1.7]}
  - {id: locker-up, kind: locker, center: [15.8, -0.85], size: [0.5, 0.45, 1.85]}
  - {id: cabinet-2, kind: cabinet, center: [16.6, 0.9], size: [0.8, 0.4, 1.5]}
  - {id: desk-a, kind: desk, center: [5.8, 4.6], size: [1.4, 0.7, 0.75], yaw_deg: 75}

people:
  - {id: victim-lying, pose: lying, position: [9.6, -0.72], heading_deg: 0}
  - {id: victim-by-rack, pose: standing, position: [12.6, -0.55], heading_deg: 90, height: 1.65}
