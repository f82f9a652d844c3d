"""A camera from a ROS bag: ``sensor_msgs/Image`` frames, the ``sensor_msgs/CameraInfo`` intrinsics and the lidar ->
camera transform from ``/tf_static``, matched to each point cloud by header stamp (``urbansg.sources.rosbag``).

The intrinsics are the rectified projection ``P`` when CameraInfo carries one, else ``K``; distortion is not undone,
so give the rectified image topic (``image_rect``) when there is one. Images are kept as RGB ``uint8``
(encodings rgb8, bgr8, rgba8, bgra8, mono8).
"""
from __future__ import annotations

from collections import deque

import numpy as np
from scipy.spatial.transform import Rotation

from urbansg.sources.base import CameraIntrinsics, DatasetError

IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
TF_STATIC = "/tf_static"
MAX_DT_S = 0.05  # an image further than this from a cloud's stamp is not that cloud's view
MAX_PENDING = 8  # clouds held back waiting for a later image (a camera that stopped must not buffer the bag)


def stamp_of(msg) -> float:
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def image_rgb(msg) -> np.ndarray:
    """HxWx3 uint8 RGB of an Image message."""
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}.get(msg.encoding)
    if channels is None:
        raise DatasetError(f"Image encoding {msg.encoding!r} is not supported (rgb8, bgr8, rgba8, bgra8, mono8)")
    raw = np.frombuffer(bytes(msg.data), np.uint8)
    rows = raw[: msg.height * msg.step].reshape(msg.height, msg.step)[:, : msg.width * channels]
    pixels = rows.reshape(msg.height, msg.width, channels)
    if channels == 1:
        return np.repeat(pixels, 3, axis=2)
    if msg.encoding.startswith("bgr"):
        pixels = pixels[:, :, 2::-1]
    return np.ascontiguousarray(pixels[:, :, :3])


def intrinsics_of(info) -> CameraIntrinsics:
    """The pinhole of a CameraInfo message (ROS 2 field names k / p, ROS 1 K / P)."""
    P = np.asarray(getattr(info, "p", getattr(info, "P", None)), float).reshape(-1)
    K = np.asarray(getattr(info, "k", getattr(info, "K", None)), float).reshape(-1)
    if P.size == 12 and P[0] > 0:
        fx, fy, cx, cy = P[0], P[5], P[2], P[6]
    elif K.size == 9 and K[0] > 0:
        fx, fy, cx, cy = K[0], K[4], K[2], K[5]
    else:
        raise DatasetError("CameraInfo without a projection (P and K are zero)")
    return CameraIntrinsics(float(fx), float(fy), float(cx), float(cy), int(info.width), int(info.height))


def _matrix(transform) -> np.ndarray:
    t, q = transform.translation, transform.rotation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = (t.x, t.y, t.z)
    return T


def static_transform(tf_messages, parent: str, child: str) -> np.ndarray:
    """T_parent_child through the static transform tree (any chain of frames, either direction)."""
    edges: dict[str, list[tuple[str, np.ndarray]]] = {}
    for message in tf_messages:
        for stamped in message.transforms:
            a, b = stamped.header.frame_id.lstrip("/"), stamped.child_frame_id.lstrip("/")
            T_a_b = _matrix(stamped.transform)
            edges.setdefault(a, []).append((b, T_a_b))
            edges.setdefault(b, []).append((a, np.linalg.inv(T_a_b)))
    parent, child = parent.lstrip("/"), child.lstrip("/")
    best = {parent: np.eye(4)}
    todo = deque([parent])
    while todo:
        frame = todo.popleft()
        for other, T in edges.get(frame, ()):
            if other not in best:
                best[other] = best[frame] @ T
                todo.append(other)
    if child not in best:
        known = ", ".join(sorted(edges)) or "none"
        raise DatasetError(f"no transform from {parent!r} to {child!r} in {TF_STATIC} (frames there: {known})")
    return best[child]


class NearestImage:
    """Clouds and images in log order in, (cloud, image or None) out, each cloud paired with the image nearest its
    stamp within ``max_dt`` (a cloud waits until an image after it arrived or the bag ended)."""

    def __init__(self, max_dt: float = MAX_DT_S):
        self.max_dt = max_dt
        self.images: deque = deque(maxlen=16)
        self.clouds: deque = deque()

    def add_image(self, msg) -> list:
        self.images.append((stamp_of(msg), msg))
        return self._ready(final=False)

    def add_cloud(self, msg) -> list:
        self.clouds.append((stamp_of(msg), msg))
        return self._ready(final=False)

    def finish(self) -> list:
        return self._ready(final=True)

    def _ready(self, final: bool) -> list:
        out = []
        newest = self.images[-1][0] if self.images else float("-inf")
        while self.clouds and (final or newest >= self.clouds[0][0] + self.max_dt or len(self.clouds) > MAX_PENDING):
            stamp, cloud = self.clouds.popleft()
            near = min(self.images, key=lambda im: abs(im[0] - stamp), default=None)
            out.append((cloud, near[1] if near is not None and abs(near[0] - stamp) <= self.max_dt else None))
        return out
