name: trap-wall
description: 'A metal wall (0.9 m deep, 1.3 m tall) across the pick-and-place sweep,
  the static-metal task: no motion along the task gets past it, the admittance and
  the constraints hold the arm in front of it (a local minimum).'
duration_s: 15.0
config:
  trajectory:
    waypoints:
    - [-0.5, -1.4, 2.2, -2.371, -1.571, 0.0]
    - [-0.5, -1.6, 1.9, -1.871, -1.571, 0.0]
    - [0.9, -1.6, 1.9, -1.871, -1.571, 0.0]
    - [0.9, -1.4, 2.2, -2.371, -1.571, 0.0]
    max_tcp_speed_m_s: 0.3
    dwell_s: 0.3
obstacles:
- name: wall
  material: metal
  shape: box
  size: [0.9, 0.05, 1.3]
  pos: [0.78, 0.16, 0.65]
  rpy: [0.0, 0.0, 0.2]
  motion: static
