# Fig. 10 (4) of the paper: two people's hands approach the same link at once.
name: two-humans-one-link
description: >
  While the arm sweeps from the pick to the place pose, one person's hand comes at the
  forearm from the side it moves towards, and another's reaches down onto it from above.
  Both follow the forearm, hand first, stop 40 mm from it, hold for 1.5 s and withdraw.
duration_s: 9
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
  - name: person_a
    material: human
    shape: human_arm
    pos: [0.45, -0.15, 0.68]
    motion: approach
    aim: true                  # hand first, along the direction it moves
    target: {link: forearm_link, offset: [0.0, 0.0, 0.3]}
    start_s: 1.8
    speed_m_s: 0.2
    stop_distance_m: 0.04
    hold_s: 1.5
  - name: person_b
    material: human
    shape: human_arm
    pos: [0.33, 0.30, 1.05]
    motion: approach
    aim: true
    target: {link: forearm_link, offset: [0.0, 0.0, 0.45]}
    start_s: 2.0
    speed_m_s: 0.2
    stop_distance_m: 0.04
    hold_s: 1.5
