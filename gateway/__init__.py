"""The gateway: proximity boards' CAN frames -> distance, material, health on zenoh.

``core`` is the pure core (frame checks, ``calibration``, ``classifier``, ``speed``,
``health``); ``canio`` and ``cli`` are the I/O shell (``proxgate gateway``).  docs/gateway.md.
"""
