"""Where the UR10 model comes from: example-robot-data's URDF (one lookup for the
controller's pinocchio model and the pybullet arm, so both load the same file)."""

from __future__ import annotations

import importlib.metadata
from pathlib import Path

URDF_RELPATH = "cmeel.prefix/share/example-robot-data/robots/ur_description/urdf/ur10_robot.urdf"


def ur10_urdf_path() -> Path:
    """example-robot-data's UR10 URDF in this environment (its meshes use ``package://``
    paths, relative to the package's ``share`` directory)."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as e:
        raise FileNotFoundError("the example-robot-data package is not installed") from e
    p = Path(str(dist.locate_file(URDF_RELPATH)))
    if not p.is_file():
        raise FileNotFoundError(f"UR10 URDF not found at {p}")
    return p
