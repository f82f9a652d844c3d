"""ROS bags in: ``bag:PATH?topic=/points`` reads ``sensor_msgs/PointCloud2`` messages from a ROS 1 ``.bag`` file or a
ROS 2 bag folder (sqlite3 or MCAP storage) through the ``rosbags`` package, and from a standalone ``.mcap`` file
(ROS 2 messages, as Foxglove and ``ros2 bag`` write them) through ``mcap`` and ``mcap-ros2-support``.

Without ``topic`` the bag must hold exactly one PointCloud2 topic. Points need float ``x``, ``y``, ``z`` fields;
``intensity`` is kept when present (any numeric type), else 0; non-finite points (a non-dense cloud's holes) are
dropped. Stamps are the messages' header stamps. With ``image=`` and ``camera_info=`` topics each frame carries the
camera image nearest its stamp (``urbansg.sources.rosbag_camera``: intrinsics from CameraInfo, the lidar -> camera
transform from ``/tf_static``). No ground truth. A missing topic, a cloud without x, y, z, a camera without its
transform or a file rosbags cannot read is a one-line DatasetError saying which.
"""
from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np

from urbansg.sources import rosbag_camera as cam
from urbansg.sources.base import CameraFrame, DatasetError, Frame

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
_NUMPY = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}  # sensor_msgs/PointField types


def cloud_points(msg) -> np.ndarray:
    """(N, 4) float32 x, y, z, intensity of a PointCloud2 message (finite points only)."""
    fields = {f.name: f for f in msg.fields}
    missing = [axis for axis in ("x", "y", "z") if axis not in fields]
    if missing:
        raise DatasetError(f"PointCloud2 without field(s) {', '.join(missing)} (fields: {', '.join(fields) or 'none'})")
    wanted = [n for n in ("x", "y", "z", "intensity") if n in fields]
    order = ">" if msg.is_bigendian else "<"
    for name in wanted:
        if fields[name].datatype not in _NUMPY:
            raise DatasetError(f"PointCloud2 field {name!r} has unknown datatype {fields[name].datatype}")
    dtype = np.dtype({"names": wanted, "formats": [order + _NUMPY[fields[n].datatype] for n in wanted],
                      "offsets": [fields[n].offset for n in wanted], "itemsize": msg.point_step})
    raw = np.frombuffer(msg.data, np.uint8) if isinstance(msg.data, (bytes, bytearray, memoryview)) \
        else np.asarray(msg.data, dtype=np.uint8)
    rows = raw[: msg.height * msg.row_step].reshape(msg.height, msg.row_step)[:, : msg.width * msg.point_step]
    cloud = np.ascontiguousarray(rows).view(dtype).reshape(-1)
    out = np.zeros((len(cloud), 4), np.float32)
    for i, name in enumerate(wanted):
        out[:, i] = cloud[name]
    return out[np.all(np.isfinite(out[:, :3]), axis=1)]


class BagScans:
    def __init__(self, path: str | Path, topic: str | None = None, agent_id: str | None = None,
                 image: str | None = None, camera_info: str | None = None):
        self.path = Path(path)
        self.name = f"bag:{self.path.name}"
        self.agent_id = agent_id or f"bag_{self.path.stem}"
        self._mcap = self.path.is_file() and self.path.suffix.lower() == ".mcap"
        counts = self._mcap_counts() if self._mcap else self._bag_counts()
        clouds = sorted(counts)
        if topic is None and len(clouds) != 1:
            raise DatasetError(f"{self.name}: {len(clouds)} PointCloud2 topics ({', '.join(clouds) or 'none'}); "
                               "choose one with ?topic=")
        self.topic = topic or clouds[0]
        if self.topic not in clouds:
            raise DatasetError(f"{self.name}: no PointCloud2 topic {self.topic!r} (PointCloud2 topics: "
                               f"{', '.join(clouds) or 'none'})")
        self._count = counts[self.topic]
        self.image_topic = image
        self._camera = self._camera_model(image, camera_info) if image else None  # (intrinsics, frame, tf messages)
        self._T_lidar_camera: np.ndarray | None = None

    def _camera_model(self, image: str, camera_info: str) -> tuple:
        topics = self._topics()
        for wanted, kind in ((image, cam.IMAGE), (camera_info, cam.CAMERA_INFO)):
            if topics.get(wanted) != kind:
                found = ", ".join(t for t, k in sorted(topics.items()) if k == kind) or "none"
                raise DatasetError(f"{self.name}: no {kind.rsplit('/', 1)[1]} topic {wanted!r} ({kind} topics: {found})")
        info = next((m for _, m in self._messages([camera_info])), None)
        if info is None:
            raise DatasetError(f"{self.name}: no message on {camera_info!r}")
        tf = [m for _, m in self._messages([cam.TF_STATIC])] if topics.get(cam.TF_STATIC) == cam.TF_MESSAGE else []
        return cam.intrinsics_of(info), info.header.frame_id, tf

    def _topics(self) -> dict[str, str]:
        if self._mcap:
            with self._mcap_reader() as reader:
                summary = reader.get_summary()
                return {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        with self._reader() as reader:
            return {c.topic: c.msgtype for c in reader.connections}

    def _bag_counts(self) -> dict[str, int]:
        with self._reader() as reader:
            return {topic: sum(c.msgcount for c in reader.connections if c.topic == topic)
                    for topic in {c.topic for c in reader.connections if c.msgtype == POINTCLOUD2}}

    @contextmanager
    def _mcap_reader(self):
        from mcap.exceptions import McapError
        from mcap.reader import make_reader
        from mcap_ros2.decoder import DecoderFactory

        with open(self.path, "rb") as f:
            try:
                yield make_reader(f, decoder_factories=[DecoderFactory()])
            except (McapError, ValueError, EOFError) as exc:
                raise DatasetError(f"{self.name}: not a readable MCAP file ({exc})") from None

    def _mcap_counts(self) -> dict[str, int]:
        with self._mcap_reader() as reader:
            summary = reader.get_summary()
            if summary is None:
                raise DatasetError(f"{self.name}: an MCAP file without a summary (was it closed properly?)")
            counts = summary.statistics.channel_message_counts if summary.statistics else {}
            return {c.topic: int(counts.get(channel_id, 0)) for channel_id, c in summary.channels.items()
                    if summary.schemas[c.schema_id].name == POINTCLOUD2}

    @contextmanager
    def _reader(self):
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.typesys import Stores, get_typestore

        if not self.path.exists():
            raise DatasetError(f"{self.name}: no such file or folder")
        try:
            reader = AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            reader.open()
        except (AnyReaderError, OSError, ValueError) as exc:
            raise DatasetError(f"{self.name}: not a readable ROS bag ({exc})") from None
        try:
            yield reader
        finally:
            reader.close()

    def __len__(self) -> int:
        return self._count

    def _messages(self, topics: list[str]):
        """(topic, message) of ``topics`` in log-time order."""
        if self._mcap:
            with self._mcap_reader() as reader:
                for _, channel, _, decoded in reader.iter_decoded_messages(topics=topics):
                    yield channel.topic, decoded
            return
        with self._reader() as reader:
            connections = [c for c in reader.connections if c.topic in topics]
            for connection, _, raw in reader.messages(connections=connections):
                yield connection.topic, reader.deserialize(raw, connection.msgtype)

    def _paired(self):
        """(cloud, image message or None) in order."""
        if self._camera is None:
            for _, msg in self._messages([self.topic]):
                yield msg, None
            return
        pairs = cam.NearestImage()
        for topic, msg in self._messages([self.topic, self.image_topic]):
            yield from (pairs.add_cloud(msg) if topic == self.topic else pairs.add_image(msg))
        yield from pairs.finish()

    def _camera_frame(self, cloud, image) -> CameraFrame:
        intrinsics, camera_frame_id, tf = self._camera
        if self._T_lidar_camera is None:
            self._T_lidar_camera = cam.static_transform(tf, cloud.header.frame_id, camera_frame_id)
        return CameraFrame(self.image_topic, intrinsics, self._T_lidar_camera, cam.image_rgb(image))

    def __iter__(self) -> Iterator[Frame]:
        for index, (msg, image) in enumerate(self._paired()):
            try:
                points = cloud_points(msg)
                cameras = (self._camera_frame(msg, image),) if image is not None else ()
            except DatasetError as exc:
                raise DatasetError(f"{self.name} {self.topic} message {index}: {exc}") from None
            yield Frame(self.agent_id, index, float(cam.stamp_of(msg)), points, None, cameras, None, None)
