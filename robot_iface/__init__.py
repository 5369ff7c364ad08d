"""robot_iface package."""
