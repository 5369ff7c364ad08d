# Fig. 10 (3) of the paper: two metal objects approach the same link at once.
name: two-metals-one-link
description: >
  While the arm sweeps from the pick to the place pose, a metal bar comes at the forearm
  from the side it moves towards and a metal plate comes down on it from above.  Both
  follow the forearm and stop 50 mm from it (inside the 100 mm the controller keeps),
  hold for 1.5 s and withdraw.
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
  - name: bar
    material: metal
    shape: cylinder            # upright, 60 mm diameter
    radius: 0.03
    length: 0.3
    pos: [0.427, -0.12, 0.65]
    motion: approach
    target: {link: forearm_link, offset: [0.0, 0.0, 0.3]}   # the forearm's sensor ring
    start_s: 1.8
    speed_m_s: 0.15
    stop_distance_m: 0.05
    hold_s: 1.5
  - name: plate
    material: metal
    shape: box
    size: [0.2, 0.2, 0.02]
    pos: [0.35, 0.25, 1.05]
    motion: approach
    target: {link: forearm_link, offset: [0.0, 0.0, 0.45]}
    start_s: 1.8
    speed_m_s: 0.15
    stop_distance_m: 0.05
    hold_s: 1.5
