# Fig. 10 (6) of the paper: a person touches the moving arm (contact safety).
name: hand-touch
description: >
  While the arm sweeps from the pick to the place pose, a person's hand comes down onto
  the forearm's sensor ring from above, hand first, until it touches the arm; it rests
  there for 1.5 s and withdraws.  The controller should slow the arm to a stop as the
  hand closes in, so that the touch is soft (Fig. 15: the velocity reaches zero at
  contact).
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
  - name: hand
    material: human
    shape: human_arm
    pos: [0.26, 0.15, 1.15]
    motion: touch
    aim: true
    target: {link: forearm_link, offset: [0.0, 0.0, 0.3]}
    start_s: 1.8
    speed_m_s: 0.25
    hold_s: 1.5
