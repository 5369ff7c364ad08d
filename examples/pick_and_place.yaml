# Scenario of examples/pick_and_place.py: the cell of static-metal (a metal box half-way
# between the pick and the place pose), with the controller waiting for goals
# (trajectory.source: goals) instead of running the waypoints by itself.
name: pick-and-place-goals
description: >
  The static-metal cell driven from outside: the arm starts at the pick pose and holds
  it until an application (examples/pick_and_place.py) sends goals.
duration_s: 300
config:
  trajectory:
    source: goals
    waypoints:
      - [-0.5, -1.4, 2.2, -2.371, -1.571, 0.0]   # pick (down): the start pose
      - [0.9, -1.4, 2.2, -2.371, -1.571, 0.0]    # place (down)
    max_tcp_speed_m_s: 0.3
obstacles:
  - name: box
    material: metal
    shape: box
    size: [0.16, 0.15, 0.53]
    pos: [0.700, 0.296, 0.265]
    rpy: [0.0, 0.0, 0.4]
    motion: static
