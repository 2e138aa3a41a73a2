"""Standard rosbag2 bags (metadata version 9, MCAP or sqlite3, zstd) through the ``rosbags`` library.

``rosbag2`` and ``ros2 bag`` are not available from the package registry (ROS_ON_PIP.md); ``rosbags``
writes and reads the same format, so a real ROS install's ``ros2 bag play`` reads our bags. This module
is the one place that touches ``rosbags``: a typestore that knows our interfaces, a reader and a writer
whose failures (no bag, truncated file, missing topic, unknown message type) are :class:`BagError` with
a message naming the bag and the problem, and the summary ``ros2 bag info`` prints. It needs no ROS
graph: messages travel as the CDR bytes rmw uses, decoded only when asked.
"""

from __future__ import annotations

import functools
import importlib
import logging
import sqlite3
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple

from rosbags.interfaces import Connection, ConnectionExtRosbag2, Qos
from rosbags.rosbag2 import CompressionFormat, CompressionMode, Reader, ReaderError, StoragePlugin, Writer, WriterError
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import Nodetype, TypesysError
from rosbags.typesys.store import Typestore

from aegdn_ros.errors import BagError

__all__ = [
    "BAG_VERSION",
    "CAMERA_INFO_TOPIC",
    "CAMERA_TOPICS",
    "COLOR_TOPIC",
    "COMPRESSIONS",
    "DEPTH_TOPIC",
    "DETECTION_TOPICS",
    "GRASPS_TOPIC",
    "GRASP_POSE_TOPIC",
    "HAND_POSE_TOPIC",
    "STORAGES",
    "BagInfo",
    "BagMessage",
    "BagReader",
    "BagWriter",
    "TopicSummary",
    "bag_info",
    "format_info",
    "make_typestore",
    "message_class",
    "register_installed_type",
]

_LOG = logging.getLogger(__name__)

BAG_VERSION = 9
"""rosbag2 metadata version we write (Jazzy's)."""
STORAGES: Mapping[str, StoragePlugin] = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
COMPRESSIONS: Mapping[str, CompressionMode] = {
    "message": CompressionMode.MESSAGE,  # each message zstd-compressed: streams, and ros2 bag play reads it
    "file": CompressionMode.FILE,  # the whole storage file zstd-compressed once closed
    "none": CompressionMode.NONE,
}

# The bridge's and the detector's topics, absolute (the nodes declare them relative to their namespace).
COLOR_TOPIC = "/camera/color/image_raw"
DEPTH_TOPIC = "/camera/aligned_depth_to_color/image_raw"
CAMERA_INFO_TOPIC = "/camera/color/camera_info"
HAND_POSE_TOPIC = "/hand_pose"
GRASPS_TOPIC = "/grasps"
GRASP_POSE_TOPIC = "/grasp_pose"
CAMERA_TOPICS = (COLOR_TOPIC, DEPTH_TOPIC, CAMERA_INFO_TOPIC, HAND_POSE_TOPIC)
DETECTION_TOPICS = (GRASPS_TOPIC, GRASP_POSE_TOPIC)

_INTERFACES_PACKAGE = "aegdn_interfaces"
_SOURCE_INTERFACES = Path(__file__).resolve().parents[2] / _INTERFACES_PACKAGE
"""Our interfaces in the source tree: found even where the workspace's install/ is not sourced."""
_BYTES_PER_MIB = 1024.0 * 1024.0
_S_PER_NS = 1e-9


class TopicSummary(NamedTuple):
    """One topic of a bag: its message type, how many messages, and the QoS its publishers offered."""

    msgtype: str
    count: int
    offered_qos: tuple[Qos, ...]


class BagInfo(NamedTuple):
    """What ``ros2 bag info`` shows of a bag."""

    path: Path
    files: tuple[str, ...]
    size_bytes: int
    storage: str
    version: int
    ros_distro: str
    compression_format: str
    compression_mode: str
    start_ns: int
    duration_ns: int
    message_count: int
    topics: Mapping[str, TopicSummary]
    custom_data: Mapping[str, str]


class BagMessage(NamedTuple):
    """One message as stored: topic, type, the bag's timestamp (receive time, ns) and its CDR bytes."""

    topic: str
    msgtype: str
    timestamp_ns: int
    rawdata: bytes


# --- typestore -----------------------------------------------------------------------------------


def _share_dir(package: str) -> Path | None:
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
    except ImportError:  # no ament index at all: only the source tree's interfaces are found
        return None
    try:
        return Path(get_package_share_directory(package))
    except PackageNotFoundError:
        return None


def _msg_file(msgtype: str) -> Path | None:
    package, _, name = msgtype.partition("/msg/")
    roots = [_share_dir(package)]
    if package == _INTERFACES_PACKAGE:
        roots.append(_SOURCE_INTERFACES)
    for root in roots:
        if root is not None and (root / "msg" / f"{name}.msg").is_file():
            return root / "msg" / f"{name}.msg"
    return None


def _referenced_types(field_type: tuple[Any, Any]) -> Iterator[str]:
    kind, detail = field_type
    if kind == Nodetype.NAME:
        yield detail
    elif kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        yield from _referenced_types(detail[0])


def register_installed_type(typestore: Typestore, msgtype: str) -> bool:
    """Teach ``typestore`` ``msgtype`` (and the types it uses) from installed ``.msg`` files.

    Returns False when some type is found nowhere; the typestore then holds what was found.
    """
    pending, found_all = [msgtype], True
    while pending:
        name = pending.pop()
        if name in typestore.types:
            continue
        path = _msg_file(name)
        if path is None:
            found_all = False
            continue
        types = get_types_from_msg(path.read_text(encoding="utf-8"), name)
        typestore.register(types)
        for _, fields in types.values():
            for _, field_type in fields:
                pending.extend(_referenced_types(field_type))
    return found_all


def _build_typestore() -> Typestore:
    typestore = get_typestore(Stores.ROS2_JAZZY)
    share = _share_dir(_INTERFACES_PACKAGE)
    roots = [root for root in (share, _SOURCE_INTERFACES) if root is not None and (root / "msg").is_dir()]
    if not roots:
        _LOG.warning("%s not found: bags with its messages cannot be written or decoded", _INTERFACES_PACKAGE)
        return typestore
    for path in sorted((roots[0] / "msg").glob("*.msg")):
        register_installed_type(typestore, f"{_INTERFACES_PACKAGE}/msg/{path.stem}")
    return typestore


@functools.cache
def make_typestore() -> Typestore:
    """ROS 2 Jazzy's message types plus every message of ``aegdn_interfaces``; shared, so never register into it."""
    return _build_typestore()


def message_class(msgtype: str) -> type:
    """The rclpy message class of a rosbag2 type name (``sensor_msgs/msg/Image``); :class:`BagError` if absent."""
    package, _, name = msgtype.partition("/msg/")
    if not package or not name:
        raise BagError(f"{msgtype!r} is not a message type name (package/msg/Name)")
    try:
        module = importlib.import_module(f"{package}.msg")
        return getattr(module, name)  # type: ignore[no-any-return]
    except (ImportError, AttributeError) as err:
        raise BagError(
            f"message type {msgtype} is not installed here (no Python module {package}.msg with {name}); "
            "build or install its interface package, or leave its topic out"
        ) from err


# --- reading -------------------------------------------------------------------------------------


def _translate(path: Path, err: BaseException) -> BagError:
    """A :class:`BagError` that names the bag and says, in words, what is wrong with it."""
    if isinstance(err, FileNotFoundError):
        return BagError(f"{path}: not a rosbag2 bag (no such file, or a folder without metadata.yaml): {err}")
    return BagError(f"{path}: cannot read the bag (truncated or damaged file?): {type(err).__name__}: {err}")


_READ_ERRORS = (ReaderError, OSError, sqlite3.DatabaseError, ValueError, KeyError, IndexError, EOFError)
"""What ``rosbags`` raises on bad files: its ReaderError, and lower-level errors from damaged storage."""


class BagReader:
    """A rosbag2 bag (folder with metadata.yaml, or a lone ``.mcap``) opened for reading; a context manager.

    Every failure of the underlying reader, at open or while iterating, becomes a :class:`BagError`.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._typestore = make_typestore()
        try:
            self._reader = Reader(self.path)
            self._reader.open()
        except _READ_ERRORS as err:
            raise _translate(self.path, err) from err
        by_topic: dict[str, list[Connection]] = {}
        for connection in self._reader.connections:
            by_topic.setdefault(connection.topic, []).append(connection)
        self._connections = by_topic

    def __enter__(self) -> BagReader:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        """Release the storage files."""
        if self._reader.is_open:
            self._reader.close()

    @property
    def topics(self) -> dict[str, str]:
        """Message type by topic name."""
        return {topic: connections[0].msgtype for topic, connections in self._connections.items()}

    @property
    def start_ns(self) -> int:
        """Timestamp of the first message (ns); the bag's start even when it holds none."""
        return int(self._reader.start_time) if self._reader.message_count else 0

    def info(self) -> BagInfo:
        """The bag's summary (:func:`bag_info` without opening it again)."""
        reader = self._reader
        topics: dict[str, TopicSummary] = {}
        for topic, connections in self._connections.items():
            qos = tuple(
                q for c in connections if isinstance(c.ext, ConnectionExtRosbag2) for q in c.ext.offered_qos_profiles
            )
            topics[topic] = TopicSummary(connections[0].msgtype, sum(c.msgcount for c in connections), qos)
        files = (self.path,) if self.path.is_file() else tuple(sorted(p for p in self.path.iterdir() if p.is_file()))
        metadata_path = self.path / "metadata.yaml"
        version = _metadata_version(metadata_path) if metadata_path.is_file() else BAG_VERSION
        storage = "mcap" if self.path.suffix == ".mcap" else _storage_of(files)
        return BagInfo(
            path=self.path,
            files=tuple(p.name for p in files if p.name != "metadata.yaml"),
            size_bytes=sum(p.stat().st_size for p in files),
            storage=storage,
            version=version,
            ros_distro=str(reader.ros_distro or ""),
            compression_format=str(reader.compression_format or ""),
            compression_mode=str(reader.compression_mode or ""),
            start_ns=self.start_ns,
            duration_ns=int(reader.duration) if reader.message_count else 0,
            message_count=int(reader.message_count),
            topics=topics,
            custom_data=_custom_data(reader),
        )

    def require_topics(self, topics: Sequence[str]) -> None:
        """Raise :class:`BagError` naming every topic of ``topics`` the bag lacks, and what it has."""
        missing = [topic for topic in topics if topic not in self._connections]
        if missing:
            have = ", ".join(f"{t} ({m})" for t, m in sorted(self.topics.items())) or "no topics"
            raise BagError(f"{self.path}: topic(s) {', '.join(missing)} not in the bag; it has {have}")

    def require_type(self, topic: str, msgtype: str) -> None:
        """Raise :class:`BagError` when ``topic`` does not carry ``msgtype``."""
        actual = self.topics.get(topic)
        if actual != msgtype:
            raise BagError(f"{self.path}: topic {topic} carries {actual}, expected {msgtype}")

    def messages(self, topics: Sequence[str] | None = None) -> Iterator[BagMessage]:
        """Messages of ``topics`` (default: all) in timestamp order; unknown topics are a :class:`BagError`."""
        if topics is not None:
            self.require_topics(topics)
        selected = [c for t, cs in self._connections.items() if topics is None or t in topics for c in cs]
        if not selected:
            return
        iterator = self._reader.messages(connections=selected)
        while True:
            try:
                connection, timestamp, rawdata = next(iterator)
            except StopIteration:
                return
            except _READ_ERRORS as err:
                raise _translate(self.path, err) from err
            yield BagMessage(connection.topic, connection.msgtype, int(timestamp), bytes(rawdata))

    def decode(self, message: BagMessage) -> Any:
        """The ``rosbags`` message object of one stored message (fields named as in the ROS message)."""
        if message.msgtype not in self._typestore.types:
            raise BagError(
                f"{self.path}: topic {message.topic} has message type {message.msgtype}, which is unknown "
                "here (neither a ROS 2 Jazzy type nor one of our interfaces)"
            )
        try:
            return self._typestore.deserialize_cdr(message.rawdata, message.msgtype)
        except Exception as err:  # rosbags raises struct, index or value errors for damaged data
            raise BagError(
                f"{self.path}: message on {message.topic} at {message.timestamp_ns} ns does not decode as "
                f"{message.msgtype} (damaged or truncated data?): {type(err).__name__}: {err}"
            ) from err


def _custom_data(reader: Reader) -> dict[str, str]:
    metadata = getattr(reader.storage, "metadata", None)
    custom = getattr(metadata, "custom", None)
    return dict(custom or {})


def _metadata_version(path: Path) -> int:
    for line in path.read_text(encoding="utf-8").splitlines():
        key, _, value = line.strip().partition(":")
        if key == "version" and value.strip().isdigit():
            return int(value)
    return 0


def _storage_of(files: Sequence[Path]) -> str:
    suffixes = {p.suffix for p in files} | {Path(p.stem).suffix for p in files}
    return "sqlite3" if ".db3" in suffixes else "mcap"


def bag_info(path: str | Path) -> BagInfo:
    """The summary of the bag at ``path``; :class:`BagError` when it cannot be read."""
    with BagReader(path) as reader:
        return reader.info()


def format_info(info: BagInfo) -> str:
    """``ros2 bag info``'s layout, plus compression and custom data."""
    compression = f"{info.compression_format} ({info.compression_mode})" if info.compression_format else "none"
    lines = [
        f"Files:             {', '.join(info.files)}",
        f"Bag size:          {info.size_bytes / _BYTES_PER_MIB:.1f} MiB",
        f"Storage id:        {info.storage}",
        f"Version:           {info.version}",
        f"ROS Distro:        {info.ros_distro}",
        f"Compression:       {compression}",
        f"Duration:          {info.duration_ns * _S_PER_NS:.3f}s",
        f"Start:             {info.start_ns * _S_PER_NS:.3f} s",
        f"End:               {(info.start_ns + info.duration_ns) * _S_PER_NS:.3f} s",
        f"Messages:          {info.message_count}",
    ]
    prefix = "Topic information: "
    for index, (topic, summary) in enumerate(sorted(info.topics.items())):
        lead = prefix if index == 0 else " " * len(prefix)
        lines.append(
            f"{lead}Topic: {topic} | Type: {summary.msgtype} | Count: {summary.count} | Serialization Format: cdr"
        )
    if not info.topics:
        lines.append(prefix)
    for key, value in sorted(info.custom_data.items()):
        lines.append(f"Custom data:       {key}: {value}")
    return "\n".join(lines)


# --- writing -------------------------------------------------------------------------------------


class BagWriter:
    """A new rosbag2 bag folder (version 9) being written; a context manager that closes it.

    It closes the bag also when the ``with`` block raised (Ctrl-C while recording), so what was written
    stays a readable bag with its metadata.yaml.

    ``storage`` one of :data:`STORAGES`, ``compression`` one of :data:`COMPRESSIONS` (zstd). Topics are
    added with their message type, which the typestore must know (our interfaces and Jazzy's are
    known; others are looked up as installed ``.msg`` files).
    """

    def __init__(
        self,
        path: str | Path,
        storage: str = "mcap",
        compression: str = "message",
        custom_data: Mapping[str, str] | None = None,
    ) -> None:
        self.path = Path(path)
        if storage not in STORAGES:
            raise BagError(f"unknown storage {storage!r}: choose one of {', '.join(STORAGES)}")
        if compression not in COMPRESSIONS:
            raise BagError(f"unknown compression {compression!r}: choose one of {', '.join(COMPRESSIONS)}")
        self._typestore = make_typestore()
        self._connections: dict[str, Connection] = {}
        self.counts: dict[str, int] = {}
        try:
            self._writer = Writer(self.path, version=BAG_VERSION, storage_plugin=STORAGES[storage])
            if COMPRESSIONS[compression] != CompressionMode.NONE:
                self._writer.set_compression(COMPRESSIONS[compression], CompressionFormat.ZSTD)
            for key, value in (custom_data or {}).items():
                self._writer.set_custom_data(key, value)
            self._writer.open()
        except (WriterError, OSError) as err:
            raise BagError(f"cannot create bag {self.path}: {err}") from err

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def add_topic(self, topic: str, msgtype: str, offered_qos: Sequence[Qos] = ()) -> None:
        """Declare ``topic`` with its type (and its publishers' QoS, which ``ros2 bag play`` reuses)."""
        if topic in self._connections:
            raise BagError(f"{self.path}: topic {topic} was already added")
        typestore = self._typestore
        if msgtype not in typestore.types:
            # make_typestore()'s store is shared: learn the unknown type in a store of this writer's own.
            typestore = _build_typestore()
            if not register_installed_type(typestore, msgtype):
                raise BagError(
                    f"cannot record {topic}: message type {msgtype} is unknown (no installed .msg file found)"
                )
            self._typestore = typestore
        try:
            connection = self._writer.add_connection(
                topic, msgtype, typestore=typestore, offered_qos_profiles=list(offered_qos)
            )
        except (WriterError, TypesysError, KeyError) as err:
            raise BagError(f"cannot record {topic} as {msgtype}: {err}") from err
        self._connections[topic] = connection
        self.counts[topic] = 0

    def write(self, topic: str, timestamp_ns: int, rawdata: bytes) -> None:
        """Store one CDR-serialised message of an added topic at ``timestamp_ns``."""
        connection = self._connections.get(topic)
        if connection is None:
            raise BagError(f"{self.path}: topic {topic} was not added before writing")
        try:
            self._writer.write(connection, timestamp_ns, rawdata)
        except (WriterError, OSError, sqlite3.Error) as err:
            raise BagError(f"cannot write to bag {self.path}: {err}") from err
        self.counts[topic] += 1

    def write_message(self, topic: str, timestamp_ns: int, message: Any) -> None:
        """Serialise a ``rosbags`` message object of an added topic and store it."""
        connection = self._connections.get(topic)
        if connection is None:
            raise BagError(f"{self.path}: topic {topic} was not added before writing")
        self.write(topic, timestamp_ns, bytes(self._typestore.serialize_cdr(message, connection.msgtype)))

    @property
    def typestore(self) -> Typestore:
        """The types this writer knows, to build messages for :meth:`write_message`."""
        return self._typestore

    def close(self) -> None:
        """Finish the storage file and write metadata.yaml (an empty topic list is allowed)."""
        if self._writer.storage is None:
            return
        try:
            self._writer.close()
        except (WriterError, OSError, sqlite3.Error) as err:
            self._writer.abort()
            raise BagError(f"cannot finish bag {self.path}: {err}") from err
