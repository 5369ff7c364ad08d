# Fig. 10 (5) of the paper: two hands approach different links at once.
name: two-hands-two-links
description: >
  While the arm sweeps from the pick to the place pose, a person behind the robot reaches
  for the upper arm (board 3 faces them) and another reaches up at the tool from below
  (board 11).  Each hand follows its link, stops 40 mm from the arm, holds for 1.5 s and
  withdraws: the arm must keep its distance at both links at once.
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
  - name: hand_upper_arm
    material: human
    shape: human_arm
    pos: [-0.45, 0.25, 0.60]
    motion: approach
    aim: true
    target: {link: upper_arm_link, offset: [0.0, 0.0, 0.4]}   # the upper arm's sensor ring
    start_s: 1.8
    speed_m_s: 0.2
    stop_distance_m: 0.04
    hold_s: 1.5
  - name: hand_wrist
    material: human
    shape: human_arm
    pos: [0.45, 0.55, 0.10]
    motion: approach
    aim: true
    target: {link: wrist_3_link, offset: [0.0, 0.0922, 0.0]}   # the end cap
    start_s: 2.0
    speed_m_s: 0.2
    stop_distance_m: 0.04
    hold_s: 1.5
