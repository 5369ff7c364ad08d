# Fig. 10 (3) of the paper: two metal objects approach the same link at once.
name: two-metals-one-link
description: >
  While the arm sweeps from the pick to the place pose, a metal bar comes at the wrist
  from the side it moves towards, and a metal plate comes up at the tool from below
  (boards 10 and 11 face them).  Both follow the wrist and stop 50 mm from the arm
  (inside the 100 mm the controller keeps), hold for 1.5 s and withdraw.  They start
  1.23 s into the run, when the arm is 1.2 s into the task (1.8 s until the arm's 0.57 s
  stand-still at the start was removed, issue 10: the same moment of the sweep).
duration_s: 15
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
  - name: bar
    material: metal
    shape: cylinder            # upright, 60 mm diameter, 30 cm long
    radius: 0.03
    length: 0.3
    pos: [0.41, 0.52, 0.55]
    motion: approach
    target: {link: wrist_3_link}
    start_s: 1.23
    speed_m_s: 0.15
    stop_distance_m: 0.05
    hold_s: 1.5
  - name: plate
    material: metal
    shape: box
    size: [0.2, 0.2, 0.02]
    pos: [0.66, 0.10, 0.05]
    motion: approach
    target: {link: wrist_3_link, offset: [0.0, 0.0922, 0.0]}   # the end cap
    start_s: 1.23
    speed_m_s: 0.15
    stop_distance_m: 0.05
    hold_s: 1.5
