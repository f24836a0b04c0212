"""g2sr-recover-bag: copy the readable messages of a damaged MCAP recording into a new bag.

``g2sr-recover-bag SRC OUT [--overwrite]``

A recording that was cut off (power loss, ``kill -9``, a full disk) has no summary section at its end,
so indexed readers (rosbags, and with it ``g2sr-replay`` and ``g2sr-play``) refuse it. This reads SRC
front to back with the MCAP library's stream reader, as ``mcap recover`` does: every message of every
intact chunk (and every message outside chunks) goes into OUT, a rosbag2 directory with MCAP storage,
with its topic, type, log time, CDR bytes and the QoS its topic was recorded with. A chunk whose
compression is damaged, or whose records stop making sense, is read up to the damage and counted; one
whose CRC fails while its records parse is copied whole and counted apart (a byte of a message changed);
a message that does not deserialise is left out and counted; the scan stops at a record the file ends inside.

SRC is a lone ``.mcap`` file or a rosbag2 directory (its ``.mcap`` files in name order; its
``metadata.yaml`` may be missing). SRC is only read; OUT is written beside its place and moved there
when complete (``BagWriter``).
"""
from __future__ import annotations

import argparse
import logging
import struct
import sys
import zlib
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Sequence

from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Schema
from mcap.stream_reader import StreamReader, get_chunk_data_stream
from rosbags.rosbag2.metadata import parse_qos
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from g2sr_ros.bagio import BagWriter, dir_mcap_files, starts_as_mcap

log = logging.getLogger("g2sr-recover-bag")

@dataclass
class RecoveryReport:
    """What ``recover_mcap`` copied and what it could not."""

    messages: int = 0  # copied into the new bag
    per_topic: dict[str, int] = field(default_factory=dict)
    chunks: int = 0  # chunks read intact
    chunks_damaged: int = 0  # chunks read up to a damage (undecompressible: none of it)
    chunks_checksum_failed: int = 0  # chunks whose CRC fails though every record parses: all kept, one may be changed
    skipped: dict[str, int] = field(default_factory=dict)  # reason -> messages not copied
    stopped: list[str] = field(default_factory=list)  # per source file that did not end cleanly: why

    def summary(self) -> str:
        lines = [f"recovered {self.messages} messages from {self.chunks} intact chunks"]
        lines += [f"  {topic}: {n}" for topic, n in sorted(self.per_topic.items())]
        if self.chunks_damaged:
            lines.append(f"  {self.chunks_damaged} damaged chunks: their messages from the damage on are lost")
        if self.chunks_checksum_failed:
            lines.append(f"  {self.chunks_checksum_failed} chunks whose CRC fails though every record parses: their messages "
                         "are copied, and a byte of one of them may have changed")
        lines += [f"  {n} messages not copied: {why}" for why, n in sorted(self.skipped.items())]
        lines += [f"  {why}" for why in self.stopped]
        return "\n".join(lines)


def mcap_files(src: Path) -> list[Path]:
    """The MCAP files of a lone file or a rosbag2 directory (name order); ValueError when there are none."""
    if src.is_dir():
        files = dir_mcap_files(src)
        if not files:
            raise ValueError(f"{src} holds no .mcap file (an sqlite3 bag cannot be recovered by this tool)")
        return files
    if not src.is_file():
        raise FileNotFoundError(f"{src} does not exist")
    if not starts_as_mcap(src):
        raise ValueError(f"{src} is not an MCAP file (no MCAP magic at its start)")
    return [src]


class _Copier:
    """Writes one source file's messages into the output bag, resolving its schemas and channels."""

    def __init__(self, writer: BagWriter, report: RecoveryReport):
        self.writer, self.report = writer, report
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.qos: dict[int, list] = {}  # channel id -> its parsed offered_qos_profiles (a YAML parse: once)
        self.registered: set[str] = set()

    def _skip(self, why: str) -> None:
        self.report.skipped[why] = self.report.skipped.get(why, 0) + 1

    def record(self, rec) -> None:
        if isinstance(rec, Schema):
            self.schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            self.channels[rec.id] = rec
        elif isinstance(rec, Message):
            self.message(rec)

    def message(self, msg: Message) -> None:
        channel = self.channels.get(msg.channel_id)
        schema = self.schemas.get(channel.schema_id) if channel is not None else None
        if channel is None or schema is None:
            return self._skip("their channel or schema record was lost")
        if channel.message_encoding != "cdr":
            return self._skip(f"{channel.message_encoding!r} encoding, not ROS 2 CDR")
        msgtype = schema.name
        try:
            self._register(msgtype, schema)
        except Exception as err:  # noqa: BLE001 - one bad channel must not cost the others
            return self._skip(f"cannot record {channel.topic} ({err})")
        try:
            self.writer.typestore.deserialize_cdr(msg.data, msgtype)
        except Exception:  # noqa: BLE001 - damaged bytes: without CRCs (rosbags writes none) only decoding shows it
            return self._skip(f"their {msgtype} CDR does not deserialise")
        try:
            qos = self.qos.get(msg.channel_id)
            if qos is None:
                qos = self.qos[msg.channel_id] = parse_qos(channel.metadata.get("offered_qos_profiles", ""))
            self.writer.write_raw(channel.topic, msgtype, msg.data, msg.log_time, offered_qos_profiles=qos)
        except Exception as err:  # noqa: BLE001 - one bad channel must not cost the others
            return self._skip(f"cannot record {channel.topic} ({err})")
        self.report.messages += 1
        self.report.per_topic[channel.topic] = self.report.per_topic.get(channel.topic, 0) + 1

    def _register(self, msgtype: str, schema: Schema) -> None:
        """A type the Jazzy typestore lacks comes from the recorded schema (its .msg text)."""
        store = self.writer.typestore
        if msgtype in self.registered or msgtype in store.fielddefs:
            return
        if schema.encoding != "ros2msg":
            raise ValueError(f"type {msgtype} is not in the Jazzy typestore and its schema is {schema.encoding!r}, not ros2msg")
        store.register(get_types_from_msg(schema.data.decode(), msgtype))
        self.registered.add(msgtype)


_CHUNK_RECORDS = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.MESSAGE: Message}  # all a chunk may hold


# _chunk_records' damage when only the chunk's CRC fails: its records are all kept, one may hold a changed byte
CHECKSUM_ONLY = "its CRC does not match its bytes, though every record parses"


def _chunk_records(chunk: Chunk) -> tuple[list, str | None]:
    """The records of a chunk up to the first damage -> (records, what the damage is or None).

    Strict where the MCAP library's own ``breakup_chunk`` is lenient: it skips unknown opcodes and
    reads past the chunk's end silently, so a damaged record header there would cost the rest of the
    chunk unnoticed (zstd stores noise-like data uncompressed, so its bytes are there verbatim). A chunk
    whose CRC fails while every record parses keeps them all (``CHECKSUM_ONLY``): the changed byte lies
    in some message's data, which nothing here can point to, and dropping the chunk would lose the rest."""
    try:
        stream, n = get_chunk_data_stream(chunk)
        data = stream.read(n)
    except Exception as err:  # noqa: BLE001 - a zstd/lz4 error
        return [], f"cannot decompress it ({err})"
    if n != chunk.uncompressed_size:
        return [], f"it decompresses to {n} bytes, its header says {chunk.uncompressed_size}"
    records, damage = _parse_chunk(chunk, data)
    if damage is None and chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        # every record still parses: a changed byte inside a message's data, which no record shows
        return records, CHECKSUM_ONLY
    return records, damage


def _parse_chunk(chunk: Chunk, data: bytes) -> tuple[list, str | None]:
    """The records of a chunk's uncompressed bytes up to the first damage -> (records, the damage or None)."""
    n = len(data)
    records, pos = [], 0
    while pos < n:
        if n - pos < 9:
            return records, f"{n - pos} stray bytes at its end"
        opcode, length = data[pos], int.from_bytes(data[pos + 1:pos + 9], "little")
        body = data[pos + 9:pos + 9 + length]
        if opcode not in _CHUNK_RECORDS or length > n - pos - 9:
            return records, f"a garbled record header at byte {pos} of its {n}"
        sub = ReadDataStream(BytesIO(body))
        try:
            rec = Message.read(sub, length) if opcode == Opcode.MESSAGE else _CHUNK_RECORDS[opcode].read(sub)
        except Exception as err:  # noqa: BLE001 - a record body that does not parse
            return records, f"a garbled record at byte {pos} ({err})"
        if sub.count != length:
            return records, f"a record at byte {pos} whose fields do not fill its length"
        if isinstance(rec, Message) and not chunk.message_start_time <= rec.log_time <= chunk.message_end_time:
            return records, f"a message at byte {pos} stamped outside the chunk's time range"
        records.append(rec)
        pos += 9 + length
    return records, None


def _copy_file(path: Path, copier: _Copier, report: RecoveryReport) -> None:
    size = path.stat().st_size
    with open(path, "rb") as fh:
        # a record longer than the file is garbage: without the limit a damaged length would allocate it
        reader = StreamReader(fh, emit_chunks=True, record_size_limit=size)
        try:
            for rec in reader.records:
                if isinstance(rec, (DataEnd, Footer)):
                    return
                if not isinstance(rec, Chunk):
                    copier.record(rec)
                    continue
                inner, damage = _chunk_records(rec)
                if damage is None:
                    report.chunks += 1
                elif damage == CHECKSUM_ONLY:
                    report.chunks_checksum_failed += 1
                    log.warning("%s: the chunk of log times %d-%d ns: %s; its %d records are kept, and a byte of one "
                                "of its messages may have changed", path, rec.message_start_time, rec.message_end_time,
                                damage, len(inner))
                else:
                    report.chunks_damaged += 1
                    log.warning("%s: a damaged chunk (log times %d-%d ns): %s; its %d records before the damage are kept",
                                path, rec.message_start_time, rec.message_end_time, damage, len(inner))
                for r in inner:
                    copier.record(r)
        except EndOfFile:
            report.stopped.append(f"{path}: the file ends inside a record (the recording was cut off); read up to there")
        except (McapError, struct.error, ValueError, UnicodeDecodeError) as err:
            report.stopped.append(f"{path}: unreadable from byte ~{fh.tell()} on ({err}); read up to there")


def recover_mcap(src: str | Path, out: str | Path, overwrite: bool = False) -> RecoveryReport:
    """Copy the readable messages of SRC into the bag OUT (module docstring) -> what was copied.
    FileNotFoundError / ValueError when SRC is not an MCAP recording, FileExistsError when OUT is taken
    (see ``BagWriter.check_target``), ValueError when nothing could be recovered (no bag is written)."""
    src, out = Path(src), Path(out)
    files = mcap_files(src)
    report = RecoveryReport()
    source, target = src.resolve(), out.resolve()
    if target == source or target in source.parents or source in target.parents:  # SRC is only read
        raise ValueError(f"OUT {out} would replace SRC {src} or lie inside it: choose an OUT outside the damaged recording")
    BagWriter.check_target(out, overwrite, "--overwrite")
    # a typestore of its own: the recorded schemas of types Jazzy lacks are registered into it
    with BagWriter(out, overwrite=overwrite, typestore=get_typestore(Stores.ROS2_JAZZY)) as writer:
        for path in files:
            _copy_file(path, _Copier(writer, report), report)
        if report.messages == 0:
            raise ValueError(f"no message of {src} could be recovered:\n{report.summary()}")
    return report


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="g2sr-recover-bag", description=__doc__.split("\n\n")[1])
    p.add_argument("src", type=Path, help="a damaged .mcap file or rosbag2 directory")
    p.add_argument("out", type=Path, help="the new rosbag2 directory to write")
    p.add_argument("--overwrite", action="store_true", help="replace a bag already at OUT")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    try:
        report = recover_mcap(a.src, a.out, a.overwrite)
    except (OSError, ValueError) as err:
        print(f"g2sr-recover-bag: {err}", file=sys.stderr)
        return 1
    print(f"{a.out}: {report.summary()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
