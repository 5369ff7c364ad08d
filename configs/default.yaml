# proxgate default configuration (schema 1). Every key is validated at load
# (common/config.py); see docs/config.md for what each one means.
schema: 1
robot: ur10

can:
  interface: socketcan      # any python-can interface: socketcan, virtual, ...
  channel: vcan0            # can0 on the robot
  bitrate: 1000000
  receive_buffer_bytes: 4194304

zenoh:
  # Every proxgate process of this robot meets at the router (`proxgate router`).
  router: tcp/127.0.0.1:7447
  listen: []                # extra router endpoints for multi-host cells
  multicast_scouting: false
  access_control: null      # e.g. configs/zenoh-acl.json5

sensors:
  rate_hz: 100
  heartbeat_hz: 2
  max_range_mm: 200
  stale_periods: 3
  heartbeat_timeout_s: 1.5
  fault_bad_frames: 5
  fault_window_s: 1.0

# 11 dual-type boards: 4 on the upper arm, 4 on the forearm, 2 on the last wrist link,
# 1 on the end cap. position [m] and outward normal in the link's frame (URDF frames of
# example-robot-data's ur10_robot.urdf).
boards:
  - {id: 1,  name: upper_arm_px, link: upper_arm_link, position: [0.075, 0.0, 0.40],  normal: [1, 0, 0]}
  - {id: 2,  name: upper_arm_py, link: upper_arm_link, position: [0.0, 0.075, 0.40],  normal: [0, 1, 0]}
  - {id: 3,  name: upper_arm_nx, link: upper_arm_link, position: [-0.075, 0.0, 0.40], normal: [-1, 0, 0]}
  - {id: 4,  name: upper_arm_ny, link: upper_arm_link, position: [0.0, -0.075, 0.40], normal: [0, -1, 0]}
  - {id: 5,  name: forearm_px,   link: forearm_link,   position: [0.06, 0.0, 0.30],   normal: [1, 0, 0]}
  - {id: 6,  name: forearm_py,   link: forearm_link,   position: [0.0, 0.06, 0.30],   normal: [0, 1, 0]}
  - {id: 7,  name: forearm_nx,   link: forearm_link,   position: [-0.06, 0.0, 0.30],  normal: [-1, 0, 0]}
  - {id: 8,  name: forearm_ny,   link: forearm_link,   position: [0.0, -0.06, 0.30],  normal: [0, -1, 0]}
  - {id: 9,  name: wrist_px,     link: wrist_3_link,   position: [0.045, 0.05, 0.0],  normal: [1, 0, 0]}
  - {id: 10, name: wrist_nx,     link: wrist_3_link,   position: [-0.045, 0.05, 0.0], normal: [-1, 0, 0]}
  - {id: 11, name: end_cap,      link: wrist_3_link,   position: [0.0, 0.0922, 0.0],  normal: [0, 1, 0]}

controller:
  rate_hz: 125
  algorithm: vac+qp+fuzzy+vlim
  mass_kg: 10.0
  stiffness_n_m: 1000.0
  damping_ns_m: 200.0
  desired_distance_mm: 100.0
  detection_limit_mm: 200.0
  tank_min_j: 0.1
  tank_max_j: 2.0
  tank_initial_j: 1.0
  max_acceleration_m_s2: 5.0
  max_joint_acceleration_rad_s2: 8.0
  mu: 0.01
  tcp_frame: tool0
  joint_state_max_age_ticks: 2

trajectory:
  waypoints:
    - [0.0, -1.9, 1.9, -1.571, -1.571, 0.0]
    - [1.2, -1.9, 1.9, -1.571, -1.571, 0.0]
  max_tcp_speed_m_s: 0.3
  dwell_s: 0.0
  source: config            # or goals: hold the pose until a task/goal (docs/tasks.md)
  goal_tolerance_rad: 0.01  # every joint this near the last waypoint: succeeded
  stuck_timeout_s: 5.0      # no progress toward the goal this long while running: stuck
  reference_timeout_s: 0.1  # a streamed reference older than this: controlled stop

robot_iface:
  backend: pybullet
  host: 127.0.0.1
  port: 30003
  command_timeout_ticks: 3
  physics_hz: 1000

# proxgate ros2 (docs/ros2.md): proxgate's topics for ROS 2 nodes on rmw_zenoh_cpp
ros2:
  enabled: false
  domain_id: 0
  namespace: /
  node_name: proxgate
  topics: [range, joint_states, joint_velocity_cmd, controller_state, diagnostics, speed_scaling]
