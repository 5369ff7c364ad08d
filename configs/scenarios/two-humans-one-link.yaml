# Fig. 10 (4) of the paper: two people's hands approach the same link at once.
name: two-humans-one-link
description: >
  While the arm sweeps from the pick to the place pose, one person's hand reaches down
  onto the forearm from above and another's comes after it from behind, both aiming at
  the forearm's sensor ring (boards 7 and 8 face them).  Both follow the forearm, hand
  first, stop 40 mm from the arm, hold for 1.5 s and withdraw.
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
  - name: person_a
    material: human
    shape: human_arm
    pos: [0.30, 0.05, 1.10]
    motion: approach
    aim: true                  # hand first, along the direction it moves
    target: {link: forearm_link, offset: [0.0, 0.0, 0.3]}   # the forearm's sensor ring
    start_s: 1.8
    speed_m_s: 0.2
    stop_distance_m: 0.04
    hold_s: 1.5
  - name: person_b
    material: human
    shape: human_arm
    pos: [0.02, -0.47, 0.65]
    motion: approach
    aim: true
    target: {link: forearm_link, offset: [0.0, 0.0, 0.3]}
    start_s: 2.0
    speed_m_s: 0.3
    stop_distance_m: 0.04
    hold_s: 1.5
