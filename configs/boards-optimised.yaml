# proxgate config with the board layout of `proxgate coverage --optimise` (docs/evaluation.md)
schema: 1
robot: ur10
can: {interface: socketcan, channel: vcan0, bitrate: 1000000, receive_buffer_bytes: 4194304}
zenoh:
  router: tcp/127.0.0.1:7447
  listen: []
  multicast_scouting: false
  access_control: null
sensors: {rate_hz: 100, heartbeat_hz: 2, max_range_mm: 200, stale_periods: 3, heartbeat_timeout_s: 1.5,
  fault_bad_frames: 5, fault_window_s: 1.0}
boards:
- id: 1
  name: upper_arm_px
  link: upper_arm_link
  position: [0.0077, -0.1308, 0.1539]
  normal: [0.0076, -0.9987, 0.0505]
- id: 2
  name: upper_arm_py
  link: upper_arm_link
  position: [0.061, -0.0321, 0.5561]
  normal: [0.9995, -0.0076, 0.0301]
- id: 3
  name: upper_arm_nx
  link: upper_arm_link
  position: [0.0726, -0.066, 0.1519]
  normal: [0.9992, -0.029, 0.0277]
- id: 4
  name: upper_arm_ny
  link: upper_arm_link
  position: [0.0163, -0.1165, 0.4353]
  normal: [0.0076, -0.9987, 0.0505]
- id: 5
  name: forearm_px
  link: forearm_link
  position: [0.0528, 0.0596, 0.2418]
  normal: [0.9996, 0.0178, 0.0233]
- id: 6
  name: forearm_py
  link: forearm_link
  position: [0.0139, 0.0617, 0.5349]
  normal: [0.0058, 0.9999, 0.0119]
- id: 7
  name: forearm_nx
  link: forearm_link
  position: [-0.053, -0.0066, 0.2743]
  normal: [-0.9996, 0.0128, 0.0249]
- id: 8
  name: forearm_ny
  link: forearm_link
  position: [0.0252, 0.0673, 0.016]
  normal: [0.0003, 1.0, 0.0]
- id: 9
  name: wrist_px
  link: wrist_3_link
  position: [0.0374, 0.0616, 0.0203]
  normal: [0.0, -1.0, 0.0]
- id: 10
  name: wrist_nx
  link: wrist_3_link
  position: [-0.0216, 0.0921, 0.0127]
  normal: [0.0, 1.0, 0.0]
- id: 11
  name: end_cap
  link: wrist_3_link
  position: [0.0202, 0.0745, -0.0392]
  normal: [0.4243, -0.0008, -0.9055]
controller: {rate_hz: 125, algorithm: vac+qp+fuzzy+vlim, mass_kg: 10.0, stiffness_n_m: 1000.0,
  damping_ns_m: 200.0, desired_distance_mm: 100.0, detection_limit_mm: 200.0, tank_min_j: 0.1,
  tank_max_j: 2.0, tank_initial_j: 1.0, max_acceleration_m_s2: 5.0, max_joint_acceleration_rad_s2: 8.0,
  mu: 0.01, tcp_frame: tool0, joint_state_max_age_ticks: 2}
trajectory:
  waypoints:
  - [0.0, -1.9, 1.9, -1.571, -1.571, 0.0]
  - [1.2, -1.9, 1.9, -1.571, -1.571, 0.0]
  max_tcp_speed_m_s: 0.3
  dwell_s: 0.0
robot_iface: {backend: pybullet, host: 127.0.0.1, port: 30003, command_timeout_ticks: 3,
  physics_hz: 1000}
