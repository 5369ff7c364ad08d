name: lost-from-field
description: 'A plastic pole standing beside the sweep (campaign scene mem-006 of
  benchmarks/campaign_memory.py, seed 1100): the leading boards see it as the arm
  comes, lose it from their 45-degree fields as the links pass it; the paper''s method
  alone runs the arm into it.'
duration_s: 15.0
config:
  trajectory:
    waypoints:
    - [-0.7727, -1.4, 2.2, -2.371, -1.571, 0.0]
    - [-0.7727, -1.6326, 1.8246, -1.871, -1.571, 0.0]
    - [0.7605, -1.6326, 1.8246, -1.871, -1.571, 0.0]
    - [0.7605, -1.4, 2.2, -2.371, -1.571, 0.0]
    max_tcp_speed_m_s: 0.5
    dwell_s: 0.3
obstacles:
- name: o0
  material: plastic
  shape: cylinder
  radius: 0.04
  length: 1.258
  pos: [0.64, 0.307, 0.629]
  motion: static
