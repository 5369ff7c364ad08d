# Fig. 10 (2) of the paper: a person moves near the arm while it does the same task.
name: dynamic-human
description: >
  A person's hand and forearm reach horizontally into the pick-and-place sweep at wrist
  height, move along with the arm for a moment, stay in its way for about two seconds
  and withdraw.  Without avoidance the wrist runs into the hand.  The same task as
  static-metal.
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
  - name: person
    material: human
    shape: human_arm          # hand (capsule) at the origin, forearm behind it along -z
    motion: waypoints         # pointing horizontally at the robot's base (pitch -90 deg)
    waypoints:
      - {t: 0.0, pos: [1.127, 0.228, 0.52], rpy: [0.0, -1.5708, 0.2]}   # out of range
      - {t: 1.2, pos: [0.686, 0.139, 0.52], rpy: [0.0, -1.5708, 0.2]}   # into the sweep
      - {t: 2.4, pos: [0.658, 0.240, 0.52], rpy: [0.0, -1.5708, 0.35]}  # along with it
      - {t: 4.2, pos: [0.658, 0.240, 0.52], rpy: [0.0, -1.5708, 0.35]}
      - {t: 5.4, pos: [1.080, 0.394, 0.52], rpy: [0.0, -1.5708, 0.35]}  # withdrawn
