"""``proxgate record --profile ros2``: a rosbag2 bag (MCAP storage) of proxgate's topics as
ROS 2 messages, the same mapping as ``proxgate ros2`` (docs/ros2.md).

rosbags' rosbag2 writer makes the bag: a directory with ``metadata.yaml`` and one MCAP file
of profile ``ros2``, ``ros2msg`` schemas and CDR messages, which ``ros2 bag info/play``,
rosbags' reader and mcap-ros2-support open.  Log time = receive time of the proxgate
message; ``/diagnostics`` is written once a second of log time.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from common import topics
from common.config import Config
from proxgate import ros2


class Ros2BagRecorder:
    """The part of ``mcap_io.McapRecorder``'s interface that ``proxgate record`` uses."""

    def __init__(self, cfg: Config, path: str | Path) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.path = Path(path)
        if self.path.exists():
            raise ValueError(f"{self.path} exists; a recording is never overwritten")
        self.tr = ros2.Translator(cfg)
        self.prefix = topics.key(cfg.robot) + "/"
        self.writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self.writer.open()
        self.conns: dict[str, Any] = {}
        self.counts: dict[str, int] = {}
        self.raw_payloads = 0
        self._next_diag_ns: int | None = None
        self.files: list[Path] = [self.path]

    def _write(self, items: list[tuple[str, str, Any]], t_ns: int) -> None:
        for topic, ros_type, m in items:
            conn = self.conns.get(topic)
            if conn is None:
                conn = self.conns[topic] = self.writer.add_connection(
                    topic, ros_type, typestore=self.tr.ts)
            self.writer.write(conn, t_ns, bytes(self.tr.ts.serialize_cdr(m, ros_type)))
            self.counts[topic] = self.counts.get(topic, 0) + 1

    def write_zenoh(self, key: str, payload: bytes, t_ns: int) -> None:
        if not key.startswith(self.prefix):
            return
        suffix = key[len(self.prefix):]
        try:
            msg = topics.loads(payload)
        except topics.PayloadError:
            self.raw_payloads += 1
            return
        self._write(self.tr.on(suffix, msg, t_ns / 1e9), t_ns)
        if self._next_diag_ns is None or t_ns >= self._next_diag_ns:
            self._write(self.tr.diagnostics(t_ns / 1e9), t_ns)
            self._next_diag_ns = t_ns + int(ros2.DIAGNOSTICS_PERIOD_S * 1e9)

    def write_liveliness(self, key: str, alive: bool, t_ns: int) -> None:
        pass  # no ROS 2 counterpart of proxgate's process tokens in a bag

    def write_can(self, msg: Any, bus: str, t_ns: int) -> None:
        pass  # the ros2 profile holds ROS messages only; record CAN with the default profile

    def flush(self) -> None:
        pass  # rosbags writes chunks as they fill

    def close(self) -> list[Path]:
        self.writer.close()
        return self.files


def is_ros2_bag(path: str | Path) -> bool:
    """A rosbag2 bag directory (``metadata.yaml``), or an MCAP file of profile ``ros2``."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file()
    try:
        from mcap.reader import make_reader

        with open(p, "rb") as f:
            return make_reader(f).get_header().profile == "ros2"
    except Exception:  # noqa: BLE001 - not an MCAP file at all
        return False


def read_ros2_bag(path: str | Path) -> list[tuple[int, str, Any]]:
    """Every message of a ros2 bag: ``(log time ns, topic, decoded message)``."""
    from rosbags.highlevel import AnyReader

    p = Path(path)
    paths = [p] if p.is_dir() else [p.parent]
    out = []
    with AnyReader(paths, default_typestore=ros2.typestore()) as r:
        for conn, t, raw in r.messages():
            out.append((t, conn.topic, r.deserialize(raw, conn.msgtype)))
    return out
