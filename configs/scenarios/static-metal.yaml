# Fig. 10 (1) of the paper: a metal object that was not there before stands in the path.
name: static-metal
description: >
  A metal box (16 x 15 x 53 cm) standing on the table half-way through the pick-and-place
  sweep, just outside the TCP's path and under the wrist's: its top is 5 cm above the
  tool flange, so without avoidance the wrist runs into it.  The wrist's leading board
  (10) faces it all the way in; nothing is within 200 mm of the arm at the pick and the
  place poses.  The paper ran this at 0.3 m/s and 1.0 m/s (Table II): override
  trajectory.max_tcp_speed_m_s (proxgate sim --speed 1.0) for the fast run.
duration_s: 20
config:
  trajectory:
    waypoints:
      - [-0.5, -1.4, 2.2, -2.371, -1.571, 0.0]   # pick (down)
      - [-0.5, -1.6, 1.9, -1.871, -1.571, 0.0]   # lift
      - [0.9, -1.6, 1.9, -1.871, -1.571, 0.0]    # over to the place pose
      - [0.9, -1.4, 2.2, -2.371, -1.571, 0.0]    # place (down)
    max_tcp_speed_m_s: 0.3
    dwell_s: 0.3
obstacles:
  - name: box
    material: metal
    shape: box
    size: [0.16, 0.15, 0.53]
    pos: [0.700, 0.296, 0.265]
    rpy: [0.0, 0.0, 0.4]
    motion: static
