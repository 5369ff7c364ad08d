"""The ground every proxgate package stands on: the config schema, the zenoh topics and
session, systemd notification, the UR10 model's location and process helpers.

It imports nothing of proxgate's own; every component (protocol, firmware_sim, gateway,
controller, robot_iface) and every tool (``proxgate``) may import it. See
docs/architecture.md for the rule of imports.
"""
