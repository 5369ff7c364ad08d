name: wrist2-pole
description: 'A plastic pole (r 67 mm) beside the sweep at 1.0 m/s (campaign scene
  mem-015 of benchmarks/campaign_memory.py, seed 1100): the paper''s method alone
  runs wrist 2, which carries no board, into it while the wrist board 10 reads 134
  mm.'
duration_s: 12.0
config:
  trajectory:
    waypoints:
    - [-0.6587, -1.4, 2.2, -2.371, -1.571, 0.0]
    - [-0.6587, -1.5159, 1.7993, -1.871, -1.571, 0.0]
    - [0.7007, -1.5159, 1.7993, -1.871, -1.571, 0.0]
    - [0.7007, -1.4, 2.2, -2.371, -1.571, 0.0]
    max_tcp_speed_m_s: 1.0
    dwell_s: 0.3
obstacles:
- name: o0
  material: plastic
  shape: cylinder
  radius: 0.067
  length: 1.157
  pos: [0.74, 0.294, 0.578]
  motion: static
