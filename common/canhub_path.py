"""Where a ``proxgate can-hub`` channel's socket lives (docs/realtime.md, "The CAN hub"):
shared by the hub and its python-can clients (proxgate/canhub.py) and by the C firmware's
shell (firmware_sim/cboard.py), which hands the path to ``proxgate-board --hub``."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

ENV_DIR = "PROXGATE_CANHUB_DIR"
SOCKET_NAME = "hub.sock"
CHANNEL_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def base_dir() -> Path:
    """``$PROXGATE_CANHUB_DIR``, else ``$XDG_RUNTIME_DIR/proxgate-canhub``, else
    ``/tmp/proxgate-canhub-<uid>``."""
    env = os.environ.get(ENV_DIR)
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if xdg and os.path.isdir(xdg):
        return Path(xdg) / "proxgate-canhub"
    return Path("/tmp") / f"proxgate-canhub-{os.getuid()}"


def check_channel(channel: Any) -> str:
    if not isinstance(channel, str) or not CHANNEL_RE.match(channel):
        raise ValueError(f"can-hub channel: expected 1-64 characters of A-Z a-z 0-9 _ . -, "
                         f"got {channel!r}")
    return channel


def channel_dir(channel: str, directory: str | Path | None = None) -> Path:
    return Path(directory) if directory is not None else base_dir() / check_channel(channel)


def hub_socket(channel: str, directory: str | Path | None = None) -> Path:
    """The hub socket's path of ``channel`` (``directory``: the channel's own directory);
    not checked against AF_UNIX's length limit (``proxgate.canhub.socket_path`` is)."""
    return channel_dir(channel, directory) / SOCKET_NAME
