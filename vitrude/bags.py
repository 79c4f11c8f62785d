"""ROS 1 / ROS 2 bags through rosbags (no ROS install): write the simulator's, read the users'.

Writing: ROS 2 mcap (default), ROS 2 sqlite3, ROS 1 ``.bag``. Reading: any of those (a ROS 2
bag folder, a bare ``.mcap`` or ``.db3`` file, or a ``.bag`` file), streamed in time order.

Topics are found by message type when not named. Ground-truth topics (names containing
``ground_truth`` or ``groundtruth``) are never picked automatically. When several topics fit,
the error lists them and says which flag chooses one.

Images: ``sensor_msgs/CompressedImage`` (jpeg, png) and ``sensor_msgs/Image`` with encodings
rgb8, bgr8, rgba8, bgra8, mono8, mono16, the four 8-bit Bayer patterns, and yuv422 (UYVY and
YUY2). A corrupt compressed frame is skipped with a warning and counted; an unknown encoding is
an error. Stamps are the messages' header stamps; a stamp that goes backwards on a topic is an
error, a repeated stamp is skipped and counted.
"""

from __future__ import annotations

import logging
import math
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from vitrude.camera import CameraIntrinsics, CameraMount, matrix_from_quaternion
from vitrude.cvarrays import u8
from vitrude.errors import BagError, ImageDecodeError, OutputError
from vitrude.records import Frame, GnssFix, Odometry, Pose2D

log = logging.getLogger(__name__)

BagFormat = Literal["mcap", "sqlite3", "ros1"]
BAG_FORMATS: tuple[str, ...] = ("mcap", "sqlite3", "ros1")

TOPIC_IMAGE_COMPRESSED = "/camera/image_raw/compressed"
TOPIC_IMAGE_RAW = "/camera/image_raw"
TOPIC_CAMERA_INFO = "/camera/camera_info"
TOPIC_ODOM = "/odom"
TOPIC_TF_STATIC = "/tf_static"
TOPIC_GNSS = "/gnss/fix"
TOPIC_GROUND_TRUTH = "/ground_truth/odom"

T_COMPRESSED = "sensor_msgs/msg/CompressedImage"
T_IMAGE = "sensor_msgs/msg/Image"
T_CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
T_ODOMETRY = "nav_msgs/msg/Odometry"
T_NAVSAT = "sensor_msgs/msg/NavSatFix"
T_TF = "tf2_msgs/msg/TFMessage"

_TF_MSG_ROS1 = "geometry_msgs/TransformStamped[] transforms\n"


def _typestore(ros1: bool) -> Any:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if T_TF not in store.types:
        store.register(get_types_from_msg(_TF_MSG_ROS1, T_TF))
    return store


def _stamp(store: Any, stamp_ns: int) -> Any:
    time_cls = store.types["builtin_interfaces/msg/Time"]
    return time_cls(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))


def _stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def quaternion_from_yaw(yaw_rad: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation about z."""
    return (0.0, 0.0, math.sin(yaw_rad / 2), math.cos(yaw_rad / 2))


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    """Heading (rad) of a quaternion: rotation about z of its x axis projected on the plane."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


# ==============================================================================================
# Writing
# ==============================================================================================


class BagWriter:
    """Writes one bag. Use as a context manager; ``path`` is the final bag path
    (``x.mcap``, a folder ``x`` for sqlite3, ``x.bag`` for ROS 1).

    The bag is written under a temporary name beside ``path`` and renamed when closed without
    error, so a crash never leaves a half-written bag that looks whole.
    """

    def __init__(self, path: Path, fmt: BagFormat = "mcap") -> None:
        if fmt not in BAG_FORMATS:
            raise OutputError(f"unknown bag format {fmt!r}; use one of {', '.join(BAG_FORMATS)}")
        self.path = Path(path)
        self.fmt = fmt
        self.ros1 = fmt == "ros1"
        self.store = _typestore(self.ros1)
        self._tmp_root = self.path.parent / f".{self.path.name}.partial"
        self._writer: Any = None
        self._connections: dict[str, Any] = {}
        self._seq: dict[str, int] = {}

    def __enter__(self) -> BagWriter:
        if self.path.exists():
            raise OutputError(f"{self.path} already exists; remove it or choose another --out")
        if self._tmp_root.exists():
            shutil.rmtree(self._tmp_root)
        self._tmp_root.mkdir(parents=True)
        if self.ros1:
            from rosbags.rosbag1 import Writer as Writer1

            self._writer = Writer1(self._tmp_root / self.path.name)
        else:
            from rosbags.rosbag2 import StoragePlugin
            from rosbags.rosbag2 import Writer as Writer2

            plugin = StoragePlugin.MCAP if self.fmt == "mcap" else StoragePlugin.SQLITE3
            self._writer = Writer2(self._tmp_root / self.path.stem, version=9, storage_plugin=plugin)
        self._writer.open()
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        try:
            self._writer.close()
        finally:
            if exc_type is None:
                self._publish()
            shutil.rmtree(self._tmp_root, ignore_errors=True)

    def _publish(self) -> None:
        if self.ros1:
            src = self._tmp_root / self.path.name
        elif self.fmt == "mcap":
            src = self._tmp_root / self.path.stem / f"{self.path.stem}.mcap"
        else:
            src = self._tmp_root / self.path.stem
        src.rename(self.path)

    # ---- low level ---------------------------------------------------------------------------
    def _write(self, topic: str, msgtype: str, stamp_ns: int, msg: Any, receive_ns: int | None = None) -> None:
        conn = self._connections.get(topic)
        if conn is None:
            if self.ros1:
                conn = self._writer.add_connection(
                    topic, msgtype, typestore=self.store, latching=1 if topic == TOPIC_TF_STATIC else None
                )
            else:
                conn = self._writer.add_connection(topic, msgtype, typestore=self.store)
            self._connections[topic] = conn
        data = self.store.serialize_ros1(msg, msgtype) if self.ros1 else self.store.serialize_cdr(msg, msgtype)
        self._writer.write(conn, int(stamp_ns if receive_ns is None else receive_ns), data)

    def _header(self, topic: str, stamp_ns: int, frame_id: str) -> Any:
        header_cls = self.store.types["std_msgs/msg/Header"]
        if self.ros1:
            seq = self._seq.get(topic, 0)
            self._seq[topic] = seq + 1
            return header_cls(seq=seq, stamp=_stamp(self.store, stamp_ns), frame_id=frame_id)
        return header_cls(stamp=_stamp(self.store, stamp_ns), frame_id=frame_id)

    # ---- messages ----------------------------------------------------------------------------
    def write_tf_static(
        self,
        stamp_ns: int,
        parent: str,
        child: str,
        translation_m: NDArray[np.float64],
        quaternion_xyzw: tuple[float, float, float, float],
    ) -> None:
        t = self.store.types
        tf = t["geometry_msgs/msg/TransformStamped"](
            header=self._header(TOPIC_TF_STATIC + child, stamp_ns, parent),
            child_frame_id=child,
            transform=t["geometry_msgs/msg/Transform"](
                translation=t["geometry_msgs/msg/Vector3"](*(float(v) for v in translation_m)),
                rotation=t["geometry_msgs/msg/Quaternion"](*(float(v) for v in quaternion_xyzw)),
            ),
        )
        self._write(TOPIC_TF_STATIC, T_TF, stamp_ns, t[T_TF](transforms=[tf]))

    def write_camera_info(self, stamp_ns: int, k: CameraIntrinsics, frame_id: str) -> None:
        t = self.store.types
        kmat = k.matrix.ravel().astype(np.float64)
        pmat = np.array([k.fx_px, 0, k.cx_px, 0, 0, k.fy_px, k.cy_px, 0, 0, 0, 1, 0], np.float64)
        args = {
            "header": self._header(TOPIC_CAMERA_INFO, stamp_ns, frame_id),
            "height": k.height_px,
            "width": k.width_px,
            "distortion_model": "plumb_bob",
            "binning_x": 0,
            "binning_y": 0,
            "roi": t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
        }
        names = ("D", "K", "R", "P") if self.ros1 else ("d", "k", "r", "p")
        args.update(dict(zip(names, (np.array(k.distortion, np.float64), kmat, np.eye(3).ravel(), pmat), strict=True)))
        self._write(TOPIC_CAMERA_INFO, T_CAMERA_INFO, stamp_ns, t[T_CAMERA_INFO](**args))

    def write_compressed_image(
        self,
        stamp_ns: int,
        data: bytes,
        frame_id: str,
        fmt: str = "jpeg",
        topic: str = TOPIC_IMAGE_COMPRESSED,
        receive_ns: int | None = None,
    ) -> None:
        """A sensor_msgs/CompressedImage; ``receive_ns`` is the bag time if not the header stamp."""
        msg = self.store.types[T_COMPRESSED](
            header=self._header(topic, stamp_ns, frame_id), format=fmt, data=np.frombuffer(data, np.uint8)
        )
        self._write(topic, T_COMPRESSED, stamp_ns, msg, receive_ns)

    def write_raw_image(
        self,
        stamp_ns: int,
        image: NDArray[np.uint8],
        frame_id: str,
        encoding: str = "rgb8",
        topic: str = TOPIC_IMAGE_RAW,
    ) -> None:
        """A sensor_msgs/Image of ``image`` as is (its bytes must match ``encoding``)."""
        h, w = image.shape[:2]
        channels = 1 if image.ndim == 2 else image.shape[2]
        msg = self.store.types[T_IMAGE](
            header=self._header(topic, stamp_ns, frame_id),
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=0,
            step=w * channels * image.dtype.itemsize,
            data=np.ascontiguousarray(image).view(np.uint8).ravel(),
        )
        self._write(topic, T_IMAGE, stamp_ns, msg)

    def write_odometry(
        self,
        topic: str,
        stamp_ns: int,
        pose_xyyaw: NDArray[np.float64],
        covariance_3x3: NDArray[np.float64],
        twist_v_w: tuple[float, float],
        frame_id: str,
        child_frame_id: str = "base_link",
        z_m: float = 0.0,
    ) -> None:
        t = self.store.types
        cov6 = np.zeros((6, 6))
        idx = [0, 1, 5]
        cov6[np.ix_(idx, idx)] = covariance_3x3
        cov6[2, 2] = cov6[3, 3] = cov6[4, 4] = 1e6  # z, roll, pitch: not estimated
        twist_cov = np.diag([0.01, 0.01, 1e6, 1e6, 1e6, 0.01])
        pose = t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](float(pose_xyyaw[0]), float(pose_xyyaw[1]), float(z_m)),
            orientation=t["geometry_msgs/msg/Quaternion"](*quaternion_from_yaw(float(pose_xyyaw[2]))),
        )
        twist = t["geometry_msgs/msg/Twist"](
            linear=t["geometry_msgs/msg/Vector3"](float(twist_v_w[0]), 0.0, 0.0),
            angular=t["geometry_msgs/msg/Vector3"](0.0, 0.0, float(twist_v_w[1])),
        )
        msg = t[T_ODOMETRY](
            header=self._header(topic, stamp_ns, frame_id),
            child_frame_id=child_frame_id,
            pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov6.ravel()),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=twist_cov.ravel()),
        )
        self._write(topic, T_ODOMETRY, stamp_ns, msg)

    def write_navsat(
        self,
        stamp_ns: int,
        lat_deg: float,
        lon_deg: float,
        alt_m: float,
        sigma_m: float,
        status: int,
        frame_id: str = "gnss",
    ) -> None:
        t = self.store.types
        status_cls = t["sensor_msgs/msg/NavSatStatus"]
        no_fix = status < 0
        cov = np.diag([sigma_m**2, sigma_m**2, (2 * sigma_m) ** 2]).ravel()
        msg = t[T_NAVSAT](
            header=self._header(TOPIC_GNSS, stamp_ns, frame_id),
            status=status_cls(status=int(status), service=1),
            latitude=float("nan") if no_fix else float(lat_deg),
            longitude=float("nan") if no_fix else float(lon_deg),
            altitude=float("nan") if no_fix else float(alt_m),
            position_covariance=cov,
            position_covariance_type=0 if no_fix else 1,
        )
        self._write(TOPIC_GNSS, T_NAVSAT, stamp_ns, msg)


# ==============================================================================================
# Reading
# ==============================================================================================


@dataclass(frozen=True)
class TopicSummary:
    """One topic of a bag: name, message type (ROS 2 style, e.g. sensor_msgs/msg/Image), count."""

    name: str
    msgtype: str
    count: int


@dataclass(frozen=True)
class TopicChoice:
    """Which topics to read; None means 'find by message type'."""

    image: str | None = None
    odometry: str | None = None
    camera_info: str | None = None
    gnss: str | None = None


@dataclass
class ReadStats:
    """What went wrong while streaming, per kind (reported, never silently dropped)."""

    corrupt_images: int = 0
    duplicate_stamps: int = 0
    frames: int = 0
    odometry: int = 0
    corrupt_examples: list[str] = field(default_factory=list)


def _is_ground_truth(name: str) -> bool:
    low = name.lower().replace("-", "_")
    return "ground_truth" in low or "groundtruth" in low


def bag_storage_kind(path: Path) -> str:
    """'ros1', 'mcap', 'sqlite3' or 'ros2-folder' from the path (no opening)."""
    if path.is_dir():
        return "ros2-folder"
    return {".bag": "ros1", ".mcap": "mcap", ".db3": "sqlite3"}.get(path.suffix, "unknown")


class BagReader:
    """A bag opened for reading. Use as a context manager.

    ``topics`` chooses topics by name; those left None are found by message type.
    """

    def __init__(self, path: Path | str, topics: TopicChoice | None = None) -> None:
        self.path = Path(path)
        self.choice = topics or TopicChoice()
        self.stats = ReadStats()
        self._reader: Any = None

    # ---- open / close ------------------------------------------------------------------------
    def __enter__(self) -> BagReader:
        from rosbags.highlevel import AnyReader

        if not self.path.exists():
            raise BagError(f"{self.path}: no such bag (expected a .bag or .mcap/.db3 file, or a ROS 2 bag folder)")
        if bag_storage_kind(self.path) == "unknown":
            raise BagError(
                f"{self.path}: not a bag: expected a ROS 1 .bag, a ROS 2 .mcap or .db3 file, or a ROS 2 bag folder"
            )
        try:
            self._reader = AnyReader([self.path], default_typestore=_typestore(False))
            self._reader.open()
        except Exception as err:  # rosbags raises many kinds for corrupt files
            self._reader = None
            raise BagError(
                f"{self.path}: cannot read this bag ({_short(err)}); is it complete and a ROS 1 or ROS 2 bag?"
            ) from None
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._reader is not None:
            self._reader.close()

    # ---- what is inside ----------------------------------------------------------------------
    @property
    def topics(self) -> list[TopicSummary]:
        out = []
        for name, info in sorted(self._reader.topics.items()):
            out.append(TopicSummary(name, str(info.msgtype), int(info.msgcount)))
        return out

    @property
    def start_ns(self) -> int:
        return int(self._reader.start_time)

    @property
    def end_ns(self) -> int:
        return int(self._reader.end_time)

    @property
    def message_count(self) -> int:
        return int(self._reader.message_count)

    def _candidates(self, msgtypes: tuple[str, ...]) -> list[TopicSummary]:
        return [t for t in self.topics if t.msgtype in msgtypes and not _is_ground_truth(t.name) and t.count > 0]

    def _pick(
        self, requested: str | None, msgtypes: tuple[str, ...], what: str, flag: str, required: bool
    ) -> str | None:
        if requested is not None:
            known = {t.name: t for t in self.topics}
            if requested not in known:
                raise BagError(
                    f"{self.path}: no topic {requested!r} ({what}); topics are: {', '.join(known) or 'none'}"
                )
            if known[requested].msgtype not in msgtypes:
                raise BagError(
                    f"{self.path}: topic {requested!r} is {known[requested].msgtype}, expected {' or '.join(msgtypes)} for {what}"
                )
            return requested
        found = self._candidates(msgtypes)
        if len(found) == 1:
            return found[0].name
        if len(found) > 1:
            listing = ", ".join(f"{t.name} ({t.msgtype}, {t.count})" for t in found)
            raise BagError(f"{self.path}: several {what} topics fit: {listing}; choose one with {flag}")
        if required:
            listing = ", ".join(f"{t.name} ({t.msgtype})" for t in self.topics) or "none"
            raise BagError(f"{self.path}: no {what} topic ({' or '.join(msgtypes)}) in this bag; topics are: {listing}")
        return None

    def image_topic(self, required: bool = True) -> str | None:
        return self._pick(self.choice.image, (T_COMPRESSED, T_IMAGE), "image", "--image-topic", required)

    def odometry_topic(self, required: bool = True) -> str | None:
        return self._pick(self.choice.odometry, (T_ODOMETRY,), "odometry", "--odom-topic", required)

    def camera_info_topic(self, required: bool = False) -> str | None:
        return self._pick(self.choice.camera_info, (T_CAMERA_INFO,), "camera info", "--camera-info-topic", required)

    def gnss_topic(self) -> str | None:
        return self._pick(self.choice.gnss, (T_NAVSAT,), "GNSS", "--gnss-topic", False)

    def require_messages(self) -> None:
        if self.message_count == 0:
            raise BagError(f"{self.path}: the bag holds no messages")

    # ---- streams -----------------------------------------------------------------------------
    def _messages(self, topics: list[str]) -> Iterator[tuple[str, str, int, Any]]:
        conns = [c for c in self._reader.connections if c.topic in topics]
        if not conns:  # rosbags reads every connection when given none
            return
        try:
            for conn, bag_ns, raw in self._reader.messages(connections=conns):
                try:
                    msg = self._reader.deserialize(raw, conn.msgtype)
                except Exception as err:
                    raise BagError(
                        f"{self.path}: message on {conn.topic} at {bag_ns} ns cannot be decoded ({_short(err)})"
                    ) from None
                yield conn.topic, conn.msgtype, bag_ns, msg
        except BagError:
            raise
        except Exception as err:
            raise BagError(f"{self.path}: the bag is damaged ({_short(err)})") from None

    def _stamped(self, topic: str) -> Iterator[tuple[str, int, Any]]:
        """(msgtype, header stamp, message) of a topic in time order: a repeated stamp is skipped
        and counted, a stamp that goes backwards is an error."""
        last = -1
        for _topic, msgtype, bag_ns, msg in self._messages([topic]):
            stamp = _stamp_ns(msg.header.stamp) or bag_ns
            if stamp == last:
                self.stats.duplicate_stamps += 1
                continue
            if stamp < last:
                raise BagError(
                    f"{self.path}: {topic}: stamps go backwards ({stamp} ns after {last} ns); the bag's header stamps are unsorted"
                )
            last = stamp
            yield msgtype, stamp, msg

    def frames(self) -> Iterator[Frame]:
        """Decoded frames of the image topic in time order (corrupt ones skipped and counted)."""
        topic = self.image_topic()
        assert topic is not None
        for msgtype, stamp, msg in self._stamped(topic):
            try:
                image = decode_image(msg, msgtype)
            except ImageDecodeError as err:
                if msgtype == T_IMAGE:
                    raise ImageDecodeError(f"{self.path}: {topic}: {err}") from None
                self.stats.corrupt_images += 1
                if len(self.stats.corrupt_examples) < 5:
                    self.stats.corrupt_examples.append(f"{stamp}")
                log.warning("%s: %s: skipping frame at %d ns: %s", self.path, topic, stamp, err)
                continue
            self.stats.frames += 1
            yield Frame(stamp_ns=stamp, image=image, frame_id=str(msg.header.frame_id))

    def odometry(self) -> Iterator[Odometry]:
        """Odometry records of the odometry topic in time order."""
        topic = self.odometry_topic()
        assert topic is not None
        for _msgtype, stamp, msg in self._stamped(topic):
            self.stats.odometry += 1
            yield odometry_from_msg(msg, stamp)

    def gnss(self) -> Iterator[GnssFix]:
        """GNSS fixes of the NavSatFix topic (if any) in time order; no-fix messages give None."""
        topic = self.gnss_topic()
        if topic is None:
            return
        for _topic, _type, bag_ns, msg in self._messages([topic]):
            stamp = _stamp_ns(msg.header.stamp) or bag_ns
            ok = int(msg.status.status) >= 0 and math.isfinite(msg.latitude)
            sigma = math.sqrt(max(float(msg.position_covariance[0]), 0.0)) if ok else float("nan")
            yield GnssFix(
                stamp,
                float(msg.latitude) if ok else None,
                float(msg.longitude) if ok else None,
                float(msg.altitude) if ok else None,
                sigma,
            )

    def camera_intrinsics(self) -> CameraIntrinsics | None:
        """Intrinsics from the first CameraInfo message, or None when the bag has none."""
        topic = self.camera_info_topic()
        if topic is None:
            return None
        for _t, _type, _ns, msg in self._messages([topic]):
            k = np.asarray(getattr(msg, "k", getattr(msg, "K", None)), np.float64)
            d = np.asarray(getattr(msg, "d", getattr(msg, "D", [])), np.float64)
            if k.size != 9 or k[0] <= 0:
                raise BagError(f"{self.path}: {topic}: CameraInfo has no valid K matrix")
            dist = tuple(float(v) for v in (list(d[:5]) + [0.0] * 5)[:5])
            return CameraIntrinsics(
                width_px=int(msg.width),
                height_px=int(msg.height),
                fx_px=float(k[0]),
                fy_px=float(k[4]),
                cx_px=float(k[2]),
                cy_px=float(k[5]),
                distortion=dist,  # type: ignore[arg-type]
            )
        return None

    def static_transforms(self) -> dict[tuple[str, str], tuple[NDArray[np.float64], NDArray[np.float64]]]:
        """All /tf_static transforms: (parent, child) -> (R (3, 3), t (3,))."""
        tf_topics = [t.name for t in self.topics if t.msgtype == T_TF and t.name.endswith("tf_static")]
        out: dict[tuple[str, str], tuple[NDArray[np.float64], NDArray[np.float64]]] = {}
        for _t, _type, _ns, msg in self._messages(tf_topics):
            for tf in msg.transforms:
                q = tf.transform.rotation
                tr = tf.transform.translation
                key = (str(tf.header.frame_id).lstrip("/"), str(tf.child_frame_id).lstrip("/"))
                out[key] = (matrix_from_quaternion(q.x, q.y, q.z, q.w), np.array([tr.x, tr.y, tr.z]))
        return out

    def camera_frame_id(self) -> str | None:
        """The image topic's header frame_id (from its first message)."""
        topic = self.image_topic(required=False)
        if topic is None:
            return None
        for _t, _type, _ns, msg in self._messages([topic]):
            return str(msg.header.frame_id).lstrip("/")
        return None

    def camera_mount(self, base_frames: tuple[str, ...] = ("base_link", "base_footprint")) -> CameraMount | None:
        """The camera mount from /tf_static (chain from the base frame to the image frame)."""
        frame = self.camera_frame_id()
        if not frame:
            return None
        transforms = self.static_transforms()
        for base in base_frames:
            chain = _compose_chain(transforms, base, frame)
            if chain is not None:
                return mount_from_transform(*chain)
        return None


def _compose_chain(
    transforms: dict[tuple[str, str], tuple[NDArray[np.float64], NDArray[np.float64]]], parent: str, child: str
):
    """Compose static transforms from ``parent`` down to ``child`` (breadth-first), or None."""
    frontier: list[tuple[str, NDArray[np.float64], NDArray[np.float64]]] = [(parent, np.eye(3), np.zeros(3))]
    seen = {parent}
    while frontier:
        frame, r, t = frontier.pop(0)
        if frame == child:
            return r, t
        for (p, c), (rc, tc) in transforms.items():
            if p == frame and c not in seen:
                seen.add(c)
                frontier.append((c, r @ rc, r @ tc + t))
    return None


def mount_from_transform(rotation_base_optical: NDArray[np.float64], translation_m: NDArray[np.float64]) -> CameraMount:
    """A :class:`CameraMount` from the transform base_link -> camera optical frame."""
    from vitrude.camera import _BASE_FROM_OPTICAL

    r_mount = rotation_base_optical @ _BASE_FROM_OPTICAL.T  # = Rz(yaw) Ry(pitch) Rx(roll)
    pitch = math.asin(max(-1.0, min(1.0, -r_mount[2, 0])))
    yaw = math.atan2(r_mount[1, 0], r_mount[0, 0])
    roll = math.atan2(r_mount[2, 1], r_mount[2, 2])
    return CameraMount(
        x_m=float(translation_m[0]),
        y_m=float(translation_m[1]),
        z_m=float(translation_m[2]),
        yaw_deg=math.degrees(yaw),
        pitch_deg=math.degrees(pitch),
        roll_deg=math.degrees(roll),
    )


def odometry_from_msg(msg: Any, stamp_ns: int) -> Odometry:
    """nav_msgs/Odometry -> :class:`Odometry` (x, y, yaw and their 3x3 covariance)."""
    p = msg.pose.pose.position
    q = msg.pose.pose.orientation
    cov6 = np.asarray(msg.pose.covariance, np.float64).reshape(6, 6)
    idx = [0, 1, 5]
    cov = cov6[np.ix_(idx, idx)]
    return Odometry(
        stamp_ns=stamp_ns,
        pose_odom_base=Pose2D(float(p.x), float(p.y), yaw_from_quaternion(q.x, q.y, q.z, q.w)),
        covariance=cov,
    )


# ---- image decoding --------------------------------------------------------------------------

_BAYER = {
    "bayer_rggb8": cv2.COLOR_BayerBG2RGB,
    "bayer_bggr8": cv2.COLOR_BayerRG2RGB,
    "bayer_gbrg8": cv2.COLOR_BayerGR2RGB,
    "bayer_grbg8": cv2.COLOR_BayerGB2RGB,
}
SUPPORTED_ENCODINGS = (
    "rgb8",
    "bgr8",
    "rgba8",
    "bgra8",
    "mono8",
    "mono16",
    "yuv422",
    "uyvy",
    "yuv422_yuy2",
    "yuyv",
    *_BAYER,
)


def decode_image(msg: Any, msgtype: str) -> NDArray[np.uint8]:
    """A CompressedImage or Image message -> (H, W, 3) uint8 RGB. Raises ImageDecodeError."""
    if msgtype == T_COMPRESSED:
        return decode_compressed(bytes(msg.data), str(msg.format))
    return decode_raw(
        np.asarray(msg.data, np.uint8),
        str(msg.encoding),
        int(msg.height),
        int(msg.width),
        int(msg.step),
        bool(msg.is_bigendian),
    )


def decode_compressed(data: bytes, fmt: str = "jpeg") -> NDArray[np.uint8]:
    """JPEG or PNG bytes -> RGB. Truncated files are rejected (OpenCV would half-decode them)."""
    if len(data) < 8:
        raise ImageDecodeError(f"compressed image of {len(data)} bytes is empty or truncated")
    if data[:2] == b"\xff\xd8":
        if b"\xff\xd9" not in data[-64:]:
            raise ImageDecodeError("JPEG is truncated (no end-of-image marker)")
    elif data[:8] == b"\x89PNG\r\n\x1a\n":
        if b"IEND" not in data[-32:]:
            raise ImageDecodeError("PNG is truncated (no IEND chunk)")
    else:
        raise ImageDecodeError(f"compressed image is neither JPEG nor PNG (format field {fmt!r})")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ImageDecodeError("compressed image cannot be decoded (corrupt data)")
    return u8(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))


def decode_raw(
    data: NDArray[np.uint8], encoding: str, height: int, width: int, step: int, bigendian: bool = False
) -> NDArray[np.uint8]:
    """sensor_msgs/Image data -> RGB for the encodings in SUPPORTED_ENCODINGS."""
    enc = encoding.lower()
    channels = {
        "rgb8": 3,
        "bgr8": 3,
        "rgba8": 4,
        "bgra8": 4,
        "mono8": 1,
        "mono16": 2,
        "yuv422": 2,
        "uyvy": 2,
        "yuv422_yuy2": 2,
        "yuyv": 2,
    }
    if enc in _BAYER:
        bpp = 1
    elif enc in channels:
        bpp = channels[enc]
    else:
        raise ImageDecodeError(f"unknown image encoding {encoding!r}; supported: {', '.join(SUPPORTED_ENCODINGS)}")
    if height <= 0 or width <= 0 or step < width * bpp or data.size < step * height:
        raise ImageDecodeError(
            f"image data of {data.size} bytes does not fit {width}x{height} {encoding} (step {step})"
        )
    rows = data[: step * height].reshape(height, step)[:, : width * bpp]
    if enc == "mono16":
        arr = rows.copy().view(">u2" if bigendian else "<u2").reshape(height, width)
        gray = (arr >> 8).astype(np.uint8)
        return u8(cv2.cvtColor(gray, cv2.COLOR_GRAY2RGB))
    if enc in _BAYER:
        return u8(cv2.cvtColor(np.ascontiguousarray(rows), _BAYER[enc]))
    pix = np.ascontiguousarray(rows).reshape(height, width, bpp)
    if enc == "rgb8":
        return pix.copy()
    if enc == "bgr8":
        return pix[:, :, ::-1].copy()
    if enc == "rgba8":
        return pix[:, :, :3].copy()
    if enc == "bgra8":
        return pix[:, :, 2::-1].copy()
    if enc == "mono8":
        return u8(cv2.cvtColor(pix[:, :, 0], cv2.COLOR_GRAY2RGB))
    if enc in ("yuv422", "uyvy"):
        return u8(cv2.cvtColor(pix, cv2.COLOR_YUV2RGB_UYVY))
    return u8(cv2.cvtColor(pix, cv2.COLOR_YUV2RGB_YUY2))


def _short(err: BaseException) -> str:
    text = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
    return text[:200]
