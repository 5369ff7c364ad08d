# Fig. 10 (2) of the paper: a person moves near the arm while it does the same task.
name: dynamic-human
description: >
  A person's hand and forearm reach horizontally into the pick-and-place sweep at wrist
  height, stay in the arm's way for about two seconds while sliding along it, and
  withdraw.  Without avoidance the wrist runs into the hand.  The same task as
  static-metal.
duration_s: 8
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
  - name: person
    material: human
    shape: human_arm          # hand (capsule) at the origin, forearm behind it along -z
    rpy: [0.0, -1.5708, 0.2]  # pointing horizontally towards the robot's base
    motion: waypoints
    waypoints:
      - {t: 0.0, pos: [1.127, 0.228, 0.52]}   # out of the sensors' range
      - {t: 1.2, pos: [0.686, 0.139, 0.52]}   # reaching into the sweep
      - {t: 2.4, pos: [0.699, 0.035, 0.52]}   # sliding along with the arm
      - {t: 4.2, pos: [0.699, 0.035, 0.52]}
      - {t: 5.4, pos: [1.127, 0.228, 0.52]}   # withdrawn
