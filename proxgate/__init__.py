"""proxgate: the tools that assemble the components (the CLI, sim, replay, record, monitor,
router, can-hub, calibrate). The shared ground they and the components stand on is ``common``."""

__version__ = "0.1.0"
