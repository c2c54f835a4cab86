# Two people close together, written down before any victim logic was tuned on it.
# The default site, but at its east end a standing person and a person lying at their
# feet, 1.2 m apart (centre to centre), beside the debris pile; the lying person of the
# default site stays by door C. The upright cabinet is gone (it would overlap the pair).
# Ground truth: three people, each must be one confirmed victim (not one victim for two,
# not three for one): victim-lying (9.6, -0.72) lying, victim-standing (17.2, 0.5)
# standing, victim-pair-lying (16.9, -0.65) lying along y.
extends: default.yaml
name: close-pair
description: default site with two people close together beside the debris pile

obstacles:
  - {id: chair-1, kind: chair, center: [3.2, 0.7], size: [0.85, 0.5, 0.5], yaw_deg: 20}
  - {id: locker-1, kind: locker, center: [14.0, -0.75], size: [1.8, 0.45, 0.5], yaw_deg: 8}
  - {id: desk-a, kind: desk, center: [5.8, 4.6], size: [1.4, 0.7, 0.75], yaw_deg: 75}

people:
  - {id: victim-lying, pose: lying, position: [9.6, -0.72], heading_deg: 0}
  - {id: victim-standing, pose: standing, position: [17.2, 0.5], heading_deg: 180, height: 1.72}
  - {id: victim-pair-lying, pose: lying, position: [16.9, -0.65], heading_deg: 100, height: 1.6}
