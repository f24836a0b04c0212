"""g2sr-recover-bag: cut-off and damaged MCAP recordings give back every message they still hold."""
import hashlib
import os
import zlib
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader, get_chunk_data_stream
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from g2sr_ros.bagio import BagReader, BagWriter, seal_chunk_crcs
from g2sr_ros.recover_bag import main as recover_main
from g2sr_ros.recover_bag import recover_mcap
from msg_adapters import color_to_image_msg

T0 = 1_700_000_000_000_000_000
IMAGE = "/camera/color/image_raw"


def write_images(path: Path, n: int = 20) -> list[tuple[str, int, bytes]]:
    """A bag of n 256x256 noise images (incompressible: ~200 KB each, so several MCAP chunks) ->
    [(topic, log time, CDR bytes)] as the bag holds them."""
    rng = np.random.default_rng(0)
    with BagWriter(path) as w:
        for i in range(n):
            t = T0 + i * 100_000_000
            w.write(IMAGE, color_to_image_msg(rng.integers(0, 256, (256, 256, 3), dtype=np.uint8), t, "cam"), t)
    return read_all(path)


def read_all(path: Path) -> list[tuple[str, int, bytes]]:
    with BagReader(path) as r:
        out = [(topic, t, data) for topic, _, t, data in r.raw_messages()]
        assert r.read_error is None
    return out


def the_mcap(bag: Path) -> Path:
    (f,) = bag.glob("*.mcap")
    return f


def chunk_spans(path: Path) -> list[tuple[int, int, int, int]]:
    """(start offset, length, first and last log time) of each chunk, from the intact file's index."""
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    return [(c.chunk_start_offset, c.chunk_length, c.message_start_time, c.message_end_time) for c in summary.chunk_indexes]


def recording(tmp_path: Path) -> tuple[list, Path, list]:
    """write_images' messages, its bag's MCAP file and that file's chunk_spans."""
    msgs = write_images(tmp_path / "rec")
    f = the_mcap(tmp_path / "rec")
    return msgs, f, chunk_spans(f)


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_cut_off_recording_is_refused_with_a_hint_then_recovered_up_to_the_cut(tmp_path):
    msgs, f, spans = recording(tmp_path)
    assert len(spans) >= 3
    # cut inside the third chunk: the first two survive whole
    start, length, _, _ = spans[2]
    os.truncate(f, start + length // 2)
    (tmp_path / "rec" / "metadata.yaml").unlink()  # the recorder died before writing it, too
    digest = sha(f)
    with pytest.raises(ValueError, match="g2sr-recover-bag"):
        BagReader(f)

    report = recover_mcap(tmp_path / "rec", tmp_path / "fixed")
    got = read_all(tmp_path / "fixed")
    assert report.chunks == 2 and report.chunks_damaged == 0
    assert len(report.stopped) == 1 and "cut off" in report.stopped[0]
    assert 0 < len(got) < len(msgs) and report.messages == len(got) == report.per_topic[IMAGE]
    assert got == msgs[: len(got)]  # the same topics, log times and bytes, in order
    assert sha(f) == digest  # the source is only read


def test_damaged_chunk_is_skipped_and_the_chunks_after_it_are_kept(tmp_path):
    msgs, f, spans = recording(tmp_path)
    start, length, t_first, t_last = spans[1]
    data = bytearray(f.read_bytes())
    # The second chunk's third message record header (opcode 5, its length): zstd keeps noise as raw
    # blocks, so it is there verbatim. Zeroed, that record and the rest of its chunk cannot be framed.
    header = bytes([5]) + (len(msgs[0][2]) + 22).to_bytes(8, "little")  # the data + channel id, sequence, two times
    at = start
    for _ in range(3):
        at = data.index(header, at + 1, start + length)
    data[at:at + 9] = bytes(9)
    f.write_bytes(bytes(data))
    first = sum(1 for _, t, _ in msgs if t < t_first)  # the first chunk's messages
    second = sum(1 for _, t, _ in msgs if t_first <= t <= t_last)

    report = recover_mcap(f, tmp_path / "fixed")
    got = read_all(tmp_path / "fixed")
    assert report.chunks_damaged == 1 and report.chunks == len(spans) - 1
    assert report.stopped == []  # the file still ends with its summary
    assert report.messages == len(got) == len(msgs) - (second - 2)  # two of the second chunk's messages kept
    assert got == msgs[:first + 2] + msgs[first + second:]  # the same bytes; the later chunks are all there


def chunk_crcs(path: Path) -> list[tuple[int, int]]:
    """(stored CRC, CRC of the uncompressed records) of each chunk of the MCAP file at path."""
    with open(path, "rb") as fh:
        chunks = [r for r in StreamReader(fh, emit_chunks=True).records if isinstance(r, Chunk)]
    out = []
    for c in chunks:
        stream, n = get_chunk_data_stream(c)
        out.append((c.uncompressed_crc, zlib.crc32(stream.read(n))))
    return out


@pytest.mark.parametrize("compress", [True, False])
def test_bags_we_write_carry_chunk_crcs(tmp_path, compress):
    with BagWriter(tmp_path / "b", compress=compress) as w:
        for i in range(3):
            w.write(IMAGE, color_to_image_msg(np.full((8, 8, 3), i, np.uint8), T0 + i, "cam"), T0 + i)
    f = the_mcap(tmp_path / "b")
    crcs = chunk_crcs(f)
    assert crcs and all(stored != 0 and stored == actual for stored, actual in crcs)  # rosbags alone writes 0
    assert seal_chunk_crcs(f) == 0  # nothing left to seal


def test_a_bag_whose_crcs_cannot_be_written_is_still_kept(tmp_path, monkeypatch, caplog):
    import g2sr_ros.bagio as bagio

    def fail(path):
        raise ValueError("the chunk parsed at byte 8 is not there")

    monkeypatch.setattr(bagio, "seal_chunk_crcs", fail)
    msgs = write_images(tmp_path / "rec", n=3)
    assert len(msgs) == 3 and all(stored == 0 for stored, _ in chunk_crcs(the_mcap(tmp_path / "rec")))
    assert "keep no CRC" in caplog.text


def test_a_changed_byte_is_caught_by_its_chunk_crc_and_recovery_keeps_every_message(tmp_path):
    msgs, f, spans = recording(tmp_path)
    start, length, _, _ = spans[1]
    data = bytearray(f.read_bytes())
    data[start + length // 2] ^= 0x10  # inside an image's pixels (zstd keeps noise verbatim): every record still parses
    f.write_bytes(bytes(data))

    with BagReader(f) as r:  # before the CRCs, this replayed a changed image without a word
        got = [(topic, t, d) for topic, _, t, d in r.raw_messages()]
        assert r.read_error is not None and "checksum" in r.read_error and "g2sr-recover-bag" in r.read_error
    assert 0 < len(got) < len(msgs) and got == msgs[: len(got)]  # what came before the chunk

    report = recover_mcap(f, tmp_path / "fixed")
    fixed = read_all(tmp_path / "fixed")
    assert report.chunks_checksum_failed == 1 and report.chunks_damaged == 0 and report.chunks == len(spans) - 1
    assert report.messages == len(fixed) == len(msgs)  # nothing is dropped for one changed byte
    changed = [(a, b) for a, b in zip(msgs, fixed) if a != b]
    assert len(changed) == 1 and changed[0][0][:2] == changed[0][1][:2]  # one message, same topic and time
    assert sum(x != y for x, y in zip(changed[0][0][2], changed[0][1][2])) == 1  # its one changed byte
    assert "CRC fails" in report.summary()


def test_a_garbled_record_length_stops_the_scan_there_without_allocating_it(tmp_path):
    msgs, f, spans = recording(tmp_path)
    start, _, t_first, _ = spans[2]
    data = bytearray(f.read_bytes())
    assert data[start] == 0x06  # the third chunk's record header: opcode, then its length
    data[start + 1:start + 9] = (2**62).to_bytes(8, "little")  # 4 EiB: read as is, a MemoryError
    f.write_bytes(bytes(data))

    report = recover_mcap(f, tmp_path / "fixed")
    assert len(report.stopped) == 1 and "unreadable from byte" in report.stopped[0]
    assert read_all(tmp_path / "fixed") == [m for m in msgs if m[1] < t_first]  # the chunks before it, whole


def test_complete_recording_round_trips_with_its_qos_and_a_type_jazzy_lacks(tmp_path):
    store = get_typestore(Stores.ROS2_JAZZY)
    msgdef = "float64 value\nstring unit\n"
    store.register(get_types_from_msg(msgdef, "my_pkg/msg/Reading"))
    reading = store.types["my_pkg/msg/Reading"]
    qos = Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL, QosTime(0, 0),
              QosTime(0, 0), QosLiveliness.AUTOMATIC, QosTime(0, 0), False)
    src = tmp_path / "rec"
    w = Writer(src, version=9, storage_plugin=StoragePlugin.MCAP)
    w.open()
    conn = w.add_connection("/sensor/reading", "my_pkg/msg/Reading", typestore=store, offered_qos_profiles=[qos])
    sent = [(T0 + i, store.serialize_cdr(reading(value=0.5 * i, unit="m"), "my_pkg/msg/Reading")) for i in range(5)]
    for t, data in sent:
        w.write(conn, t, data)
    w.close()

    report = recover_mcap(src, tmp_path / "fixed")
    assert report.messages == 5 and report.stopped == [] and report.chunks_damaged == 0
    with BagReader(tmp_path / "fixed") as r:
        (c,) = r._reader.connections
        assert c.topic == "/sensor/reading" and c.msgtype == "my_pkg/msg/Reading"
        assert c.ext.offered_qos_profiles == [qos]
        got = list(r.messages())
    assert [(t, m.value, m.unit) for _, _, t, m in got] == [(T0 + i, 0.5 * i, "m") for i in range(5)]


def test_refusals_name_the_problem(tmp_path, capsys):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a recording at all")
    with pytest.raises(ValueError, match="not an MCAP file"):
        recover_mcap(junk, tmp_path / "out")
    with pytest.raises(FileNotFoundError):
        recover_mcap(tmp_path / "nope.mcap", tmp_path / "out")
    (tmp_path / "empty_dir").mkdir()
    with pytest.raises(ValueError, match="no .mcap file"):
        recover_mcap(tmp_path / "empty_dir", tmp_path / "out")

    write_images(tmp_path / "rec", n=2)
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "notes.txt").write_text("mine")
    assert recover_main([str(tmp_path / "rec"), str(tmp_path / "taken")]) == 1
    assert "--overwrite" in capsys.readouterr().err
    assert (tmp_path / "taken" / "notes.txt").read_text() == "mine"  # never replaced: not a bag

    # only the header survived: nothing to recover, and no bag is left behind
    f = the_mcap(tmp_path / "rec")
    os.truncate(f, 40)
    with pytest.raises(ValueError, match="no message"):
        recover_mcap(f, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # nor a staging folder


def test_cli_reports_what_it_recovered(tmp_path, capsys):
    msgs = write_images(tmp_path / "rec", n=3)
    assert recover_main([str(tmp_path / "rec"), str(tmp_path / "fixed")]) == 0
    out = capsys.readouterr().out
    assert f"recovered {len(msgs)} messages" in out and f"{IMAGE}: {len(msgs)}" in out
    assert read_all(tmp_path / "fixed") == msgs


def test_out_may_not_be_src_or_hold_it_or_lie_in_it(tmp_path, capsys):
    bag = tmp_path / "bag"
    write_images(bag, n=3)
    mcap = the_mcap(bag)
    before = mcap.read_bytes()
    # the damaged recording itself, its folder (for its lone MCAP file), a folder inside it
    for src, out in ((bag, bag), (mcap, bag), (mcap, mcap), (bag, bag / "recovered")):
        assert recover_main([str(src), str(out), "--overwrite"]) == 1
        assert "would replace SRC" in capsys.readouterr().err
    assert mcap.read_bytes() == before and sorted(p.name for p in bag.iterdir()) == sorted([mcap.name, "metadata.yaml"])
