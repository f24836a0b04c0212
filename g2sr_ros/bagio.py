"""Read and write ROS 2 bags with rosbags (Jazzy typestore), no ROS installation needed to read.

Reads rosbag2 directories (MCAP or sqlite3 storage) and lone ``.mcap``/``.db3`` files; writes rosbag2
directories with MCAP storage from rclpy message objects.
"""
from __future__ import annotations

import logging
import re
import shutil
import struct
import tempfile
import zlib
from collections import Counter
from pathlib import Path
from typing import Iterable, Iterator

from mcap.opcode import Opcode
from mcap.records import Chunk
from mcap.stream_reader import StreamReader, get_chunk_data_stream
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

log = logging.getLogger(__name__)

_TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
# A fully qualified ROS 2 topic name: '/'-separated tokens of letters, digits and underscores, none empty or
# starting with a digit (ros2 bag play and rclpy refuse others)
_TOPIC_NAME = re.compile(r"(/[A-Za-z_][A-Za-z0-9_]*)+")
MCAP_MAGIC = b"\x89MCAP0\r\n"  # how an MCAP file starts: the spec's 8-byte magic, major version 0


def topic_name_problem(name: str) -> str | None:
    """Why ``name`` is not a fully qualified ROS 2 topic name, or None."""
    if _TOPIC_NAME.fullmatch(name):
        return None if "__" not in name else f"topic name {name!r} has a double underscore (reserved in ROS 2)"
    return (f"topic name {name!r} is not a fully qualified ROS 2 name: '/'-separated tokens of letters, digits and "
            "underscores, none empty or starting with a digit (e.g. /camera/color/image_raw)")


def msgtype_of(msg) -> str:
    """rclpy message object -> its ROS type name, e.g. ``sensor_msgs/msg/Image``."""
    cls = type(msg)
    parts = cls.__module__.split(".")
    if len(parts) < 2 or parts[1] not in ("msg", "srv", "action"):
        raise ValueError(f"{cls.__module__}.{cls.__name__} is not a generated ROS message class")
    return f"{parts[0]}/{parts[1]}/{cls.__name__}"


def starts_as_mcap(path: Path) -> bool:
    """The file at path begins with the MCAP magic (False where it cannot be read)."""
    try:
        with open(path, "rb") as fh:
            return fh.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    except OSError:
        return False


def dir_mcap_files(path: Path) -> list[Path]:
    """The ``.mcap`` files of a rosbag2 directory, in name order (its split files' order)."""
    return sorted(p for p in path.iterdir() if p.is_file() and p.suffix == ".mcap")


# A Chunk record: opcode (1 byte), record length (8), message start and end times (8 each), uncompressed
# size (8), then the CRC-32 of the uncompressed records (4; 0 = not computed) - the MCAP spec's layout
_CHUNK_CRC_OFFSET = 1 + 8 + 8 + 8 + 8


def seal_chunk_crcs(path: Path) -> int:
    """Write the CRC-32 of every chunk of the MCAP file at ``path`` that has none -> chunks sealed.

    rosbags writes 0 ("not computed") in every chunk's CRC field, so neither its reader nor
    ``g2sr-recover-bag`` could tell a changed byte in a chunk: a damaged image or pose would replay as
    garbage. The MCAP library parses the file; each chunk's header is checked against the record it
    parsed before its CRC field is written in place."""
    patches: list[tuple[int, bytes, int]] = []  # (record offset, its header fields as the file must hold them, CRC)
    with open(path, "r+b") as fh:
        start = len(MCAP_MAGIC)
        for record in StreamReader(fh, emit_chunks=True, record_size_limit=path.stat().st_size).records:
            end = fh.tell()  # the reader reads no further than the record it hands out
            if isinstance(record, Chunk) and record.uncompressed_crc == 0:
                stream, size = get_chunk_data_stream(record)
                fields = struct.pack("<QQQI", record.message_start_time, record.message_end_time, record.uncompressed_size, 0)
                patches.append((start, fields, zlib.crc32(stream.read(size))))
            start = end
        for at, fields, crc in patches:
            fh.seek(at)
            head = fh.read(_CHUNK_CRC_OFFSET + 4)
            if head[:1] != bytes([Opcode.CHUNK]) or head[9:] != fields:
                raise ValueError(f"{path}: the chunk parsed at byte {at} is not there; its CRC is left unset")
            fh.seek(at + _CHUNK_CRC_OFFSET)
            fh.write(struct.pack("<I", crc))
    return len(patches)


def _looks_like_mcap(path: Path) -> bool:
    """A lone MCAP file, or a directory holding one."""
    files = dir_mcap_files(path) if path.is_dir() else [path]
    return bool(files) and starts_as_mcap(files[0])


def _recovery(path: Path) -> str:
    """The command that copies what a damaged or cut-off MCAP bag at ``path`` still holds, as advice."""
    return f"`g2sr-recover-bag {path} NEW_BAG` copies its readable messages into a new bag"


def _no_metadata_reason(path: Path) -> str:
    """Why a directory without metadata.yaml cannot be read as a bag, and what can be done instead."""
    files = dir_mcap_files(path)
    if not files:
        return "the directory has no metadata.yaml and no .mcap file: it is not a rosbag2 bag"
    # rosbag2 writes metadata.yaml when a recording closes: a killed recorder leaves only the storage
    what = "the directory has no metadata.yaml (rosbag2 writes it when a recording closes)"
    recover = _recovery(path)
    if len(files) == 1:
        return f"{what}; its MCAP file can be read on its own ({files[0]}), or {recover}"
    return f"{what}; it holds {len(files)} split MCAP files: {recover}"


class BagReader:
    """Context manager over a bag: ``with BagReader(path) as bag: for topic, typ, t_ns, msg in bag.messages(): ...``."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"bag {self.path} does not exist")
        if self.path.is_dir() and not (self.path / "metadata.yaml").is_file():
            raise ValueError(f"cannot open bag {self.path}: {_no_metadata_reason(self.path)}")
        self.decode_errors = 0
        self.decode_errors_by_topic: Counter[str] = Counter()
        self.read_error: str | None = None  # set when the storage itself failed mid-iteration
        try:
            self._reader = AnyReader([self.path], default_typestore=_TYPESTORE)
            self._reader.open()
        except Exception as err:  # rosbags raises several error types (even FileNotFoundError for a dir without metadata.yaml)
            hint = ""
            if _looks_like_mcap(self.path):
                hint = f" (a recording that was cut off has no index; {_recovery(self.path)})"
            raise ValueError(f"cannot open bag {self.path}: {err}{hint}") from err

    def __enter__(self) -> "BagReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._reader.stack is not None:
            self._reader.close()

    @property
    def is_ros1(self) -> bool:
        """A ROS 1 bag: ``raw_messages`` are then ROS 1 serialised, not CDR (``messages`` decodes both)."""
        return not self._reader.is2

    def topics(self) -> dict[str, str]:
        """topic -> msgtype (``sensor_msgs/msg/Image``)."""
        return {c.topic: c.msgtype for c in self._reader.connections}

    def message_count(self, topics: Iterable[str] | None = None) -> int:
        """Messages the bag's index lists (on ``topics``; default all)."""
        return sum(c.msgcount for c in self._connections(topics))

    def _connections(self, topics: Iterable[str] | None):
        if topics is None:
            return self._reader.connections
        wanted = set(topics)
        return [c for c in self._reader.connections if c.topic in wanted]

    def raw_messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, str, int, bytes]]:
        """(topic, msgtype, log_time_ns, CDR bytes; ROS 1 serialised in a ROS 1 bag) in log-time order."""
        conns = self._connections(topics)
        if not conns:
            return
        try:
            for conn, t_ns, data in self._reader.messages(connections=conns):
                yield conn.topic, conn.msgtype, int(t_ns), bytes(data)
        except Exception as err:  # a damaged chunk: stop here instead of killing the consumer
            hint = ""
            if _looks_like_mcap(self.path):
                hint = f" ({_recovery(self.path)})"
            self.read_error = f"{self.path}: storage read failed after some messages: {err}{hint}"
            log.warning(self.read_error)

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, str, int, object]]:
        """(topic, msgtype, log_time_ns, rosbags message); undecodable messages are skipped and counted in ``decode_errors``."""
        for topic, msgtype, t_ns, data in self.raw_messages(topics):
            try:
                msg = self._reader.deserialize(data, msgtype)
            except Exception as err:  # truncated/garbled CDR
                self.decode_errors += 1
                self.decode_errors_by_topic[topic] += 1
                log.warning("%s: cannot deserialize a %s on %s at %d ns: %s", self.path, msgtype, topic, t_ns, err)
                continue
            yield topic, msgtype, t_ns, msg


class BagWriter:
    """Context manager writing a rosbag2 directory with MCAP storage from rclpy messages.

    The bag is written beside ``path`` (a hidden ``.NAME.*.partial`` folder on the same file system) and
    moved to ``path`` by ``close()``: until then a bag already there (``overwrite``) is untouched, and a
    write that fails or is ``discard()``-ed (the ``with`` block raised) leaves it as it was, with no
    half-written bag in its place. ``compress`` zstd-compresses MCAP chunks (the MCAP library's own
    default; ros2 bag, Foxglove and rosbags all read it). Before the move every chunk gets its CRC
    (``seal_chunk_crcs``), so that a byte changed on disk later is an error, not a replayed message.
    """

    def __init__(self, path: str | Path, overwrite: bool = False, compress: bool = True, typestore=None):
        self.path = Path(path)
        self.typestore = _TYPESTORE if typestore is None else typestore  # the message types it can record
        self.overwrite = overwrite
        self.check_target(self.path, overwrite)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # a short prefix: a long bag name plus the staging decoration must still be a valid file name
        self._staging = Path(tempfile.mkdtemp(prefix=f".{self.path.name[:64]}.", suffix=".partial", dir=self.path.parent))
        try:
            # the bag's own name inside the staging folder: rosbag2 names its MCAP file after the folder
            self._writer = Writer(self._staging / self.path.name, version=9, storage_plugin=StoragePlugin.MCAP)
            if compress:
                self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
            self._writer.open()
        except BaseException:
            shutil.rmtree(self._staging, ignore_errors=True)
            raise
        self._connections: dict[str, object] = {}
        self.counts: dict[str, int] = {}

    @staticmethod
    def is_bag(path: str | Path) -> bool:
        """A rosbag2 directory (metadata.yaml inside) or a lone bag file (MCAP magic or SQLite header)."""
        p = Path(path)
        if p.is_dir() and not p.is_symlink():
            return (p / "metadata.yaml").is_file()
        if not p.is_file():
            return False
        with open(p, "rb") as fh:
            head = fh.read(16)
        return head.startswith(MCAP_MAGIC) or head.startswith(b"SQLite format 3\x00")

    @classmethod
    def check_target(cls, path: str | Path, overwrite: bool, overwrite_flag: str = "overwrite=True") -> None:
        """FileExistsError unless a bag may be written at path: nothing is there, or (overwrite) a bag is.
        Only ever a bag is replaced (a rosbag2 directory or a lone bag file), never a user's other files.
        ``overwrite_flag``: what the refusal tells the user to pass (a command line's own option)."""
        p = Path(path)
        if not (p.exists() or p.is_symlink()):
            return
        if not overwrite:
            raise FileExistsError(f"{p} exists; pass {overwrite_flag} to replace it")
        if not cls.is_bag(p):
            raise FileExistsError(f"{p} exists and is not a rosbag2 bag (no metadata.yaml, not an MCAP or SQLite file); "
                                  "refusing to replace it")

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is None:
            self.close()
        else:
            self.discard()

    @property
    def closed(self) -> bool:
        return self._writer is None

    def close(self) -> None:
        """Finish the bag and move it to ``path``, replacing the bag there (overwrite). If finishing or
        moving fails, the bag that was at ``path`` stays and the new one is gone (the error is raised)."""
        if self._writer is None:
            return
        writer, self._writer = self._writer, None
        keep_staging = False
        try:
            writer.close()
            new, old = self._staging / self.path.name, None
            for mcap_file in dir_mcap_files(new):
                try:
                    seal_chunk_crcs(mcap_file)
                except Exception as err:  # noqa: BLE001 - CRC 0 means "not computed": the bag is whole without them
                    log.warning("%s: its chunks keep no CRC (%s)", self.path, err)
            self.check_target(self.path, self.overwrite)  # again: something may have appeared since
            if self.path.exists() or self.path.is_symlink():
                old = self._staging / "replaced"
                self.path.rename(old)
            try:
                new.rename(self.path)
            except OSError as err:
                if old is not None:
                    try:
                        old.rename(self.path)
                    except OSError:  # the old bag must not go with the staging folder
                        keep_staging = True
                        raise OSError(f"could not move the new bag to {self.path} ({err}) nor the old one back: "
                                      f"the old bag is {old}, the new one {new}") from err
                raise
        finally:
            if not keep_staging:
                shutil.rmtree(self._staging, ignore_errors=True)

    def discard(self) -> None:
        """Drop what was written; ``path`` is left as it was."""
        if self._writer is None:
            return
        writer, self._writer = self._writer, None
        try:
            writer.close()
        except Exception as exc:  # noqa: BLE001 - the bag is dropped anyway
            log.debug("closing a discarded bag failed: %s", exc)
        finally:
            shutil.rmtree(self._staging, ignore_errors=True)

    def _connection(self, topic: str, msgtype: str, offered_qos_profiles=()):
        conn = self._connections.get(topic)
        if conn is None:
            problem = topic_name_problem(topic)
            if problem is not None:
                raise ValueError(f"cannot record it: {problem}")
            if msgtype not in self.typestore.fielddefs:
                raise ValueError(f"message type {msgtype} is not in the Jazzy typestore; cannot record it")
            conn = self._writer.add_connection(topic, msgtype, typestore=self.typestore,
                                               offered_qos_profiles=offered_qos_profiles)
            self._connections[topic] = conn
        elif conn.msgtype != msgtype:
            raise ValueError(f"topic {topic} already carries {conn.msgtype}, cannot write a {msgtype}")
        return conn

    def write_raw(self, topic: str, msgtype: str, data: bytes, stamp_ns: int, offered_qos_profiles=()) -> None:
        """Write CDR bytes as they are (e.g. copied from another bag). ``offered_qos_profiles`` (rosbags
        ``Qos``) are recorded for the topic with its first message."""
        if self._writer is None:
            raise ValueError(f"BagWriter {self.path} is closed")
        self._writer.write(self._connection(topic, msgtype, offered_qos_profiles), int(stamp_ns), bytes(data))
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def write(self, topic: str, msg, stamp_ns: int) -> None:
        """Serialise an rclpy message and write it with log time ``stamp_ns``."""
        from rclpy.serialization import serialize_message  # rclpy only where messages are built

        self.write_raw(topic, msgtype_of(msg), serialize_message(msg), stamp_ns)
