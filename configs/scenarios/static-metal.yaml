name: static-metal
description: >
  Fig. 10 (1): a metal box (16 x 15 x 53 cm) that was not there when the task was taught
  stands on the table on the robot's path, half-way through the pick-and-place sweep: the
  TCP's path runs through the middle of its footprint and its top is 5 cm above the tool
  flange, so without avoidance the tool and wrist run into it.  The wrist's leading board
  (10) faces it as the arm comes; nothing is within 200 mm of the arm at the pick and the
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
    pos: [0.599, 0.289, 0.265]
    rpy: [0.0, 0.0, 0.449]
    motion: static
