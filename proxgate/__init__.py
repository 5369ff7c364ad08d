"""proxgate: proximity-sensor safety for a UR10 (CLI, config schema and shared plumbing)."""

__version__ = "0.1.0"
