# Fig. 10 (1) of the paper: a metal object that was not there before stands in the path.
name: static-metal
description: >
  A metal box (18 x 15 x 62 cm) standing on the table in the middle of the pick-and-place
  sweep, its top at the height the forearm and the wrist pass: without avoidance the
  forearm hits it half-way.  Well clear (> 200 mm) of every sensor at the pick and the
  place poses.  The paper ran this at 0.3 m/s and 1.0 m/s (Table II): override
  trajectory.max_tcp_speed_m_s for the fast run.
duration_s: 8
config:
  trajectory:
    waypoints:
      - [0.9, -1.4, 2.2, -2.371, -1.571, 0.0]    # pick (down)
      - [0.9, -1.6, 1.9, -1.871, -1.571, 0.0]    # lift
      - [-0.5, -1.6, 1.9, -1.871, -1.571, 0.0]   # over to the place pose
      - [-0.5, -1.4, 2.2, -2.371, -1.571, 0.0]   # place (down)
    max_tcp_speed_m_s: 0.3
    dwell_s: 0.3
obstacles:
  - name: box
    material: metal
    shape: box
    size: [0.18, 0.15, 0.62]
    pos: [0.429, -0.021, 0.31]
    rpy: [0.0, 0.0, -0.05]
    motion: static
