"""Every bit of a CAN frame survives the log: hil.CanFrame version 2 (remote, error, FD, BRS, ESI, DLC,
bus name, both stamps), through FrameIO on a real loopback bus, the writer thread and the writer
process's ring, read back by our reader and by protobuf's, exported as candump -L; version 1 logs
still read."""

from __future__ import annotations

import io
import os
import shutil
import tempfile
import time
from pathlib import Path

import can
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.writer import Writer

from mwov_hil.analysis.export import can_records, export_candump
from mwov_hil.drives import io as drive_io
from mwov_hil.drives.io import FrameIO
from mwov_hil.log import channels as ch
from mwov_hil.log import schemas
from mwov_hil.log.candump import format_line, parse_line
from mwov_hil.log.mcap_read import read_summary
from mwov_hil.log.run_file import RunFile, create_log_path
from mwov_hil.log.schemas import CLASSES, F_BRS, F_ERR, F_ESI, F_EXT, F_FD, F_RTR, decode_frame, encode_frame


@pytest.fixture
def base():
    d = tempfile.mkdtemp(prefix="fb-")
    yield d
    shutil.rmtree(d, ignore_errors=True)


KINDS = [  # (can_id, data, flags, dlc): one of every kind of frame
    (0x123, b"\xde\xad\xbe\xef", 0, 4),
    (0x1ABCDE01, b"\x00", F_EXT, 1),
    (0x001, b"", F_RTR, 8),
    (0x001, b"", F_RTR, 0),
    (0x18FF0001, b"", F_RTR | F_EXT, 3),
    (0x123, bytes(range(8)), 0, 12),  # 8 bytes with a raw DLC of 12 (SocketCAN's len8_dlc)
    (0x055, bytes(range(64)), F_FD | F_BRS | F_ESI, 64),
    (0x056, bytes(range(12)), F_FD, 12),
    (0x1F000000, bytes(20), F_FD | F_EXT | F_BRS, 20),
    (0x004, bytes([0, 4, 0, 0, 0, 0, 0, 0]), F_ERR | F_EXT, 8),  # controller problem: rx warning
]


def test_the_schema_carries_every_field_and_protobuf_reads_the_fast_bytes_alike():
    for cid, data, flags, dlc in KINDS:
        b = encode_frame(
            1_700_000_000_123_456_789, cid, True, data, flags, dlc, "vcan-x", 1_700_000_000_000_000_001, True
        )
        r = decode_frame(b)
        assert (r.id, r.data, r.flags, r.dlc, r.bus, r.tx, r.bus_stamped) == (
            cid,
            data,
            flags,
            dlc,
            "vcan-x",
            True,
            True,
        )
        assert r.host_t_ns == 1_700_000_000_000_000_001
        m = CLASSES["CanFrame"].FromString(b)  # a generic protobuf reader sees the same values
        assert (m.id, m.data, m.remote, m.error, m.fd, m.brs, m.esi, m.dlc, m.bus, m.extended) == \
            (cid, data, bool(flags & F_RTR), bool(flags & F_ERR), bool(flags & F_FD), bool(flags & F_BRS),
             bool(flags & F_ESI), dlc, "vcan-x", bool(flags & F_EXT))
        # any other encoder's bytes (field order, defaults omitted) decode the same way
        assert decode_frame(m.SerializeToString()) == r
    # a long bus name and a 64-byte payload still take a path that decodes them
    long = encode_frame(5, 0x7FF, False, bytes(64), F_FD, None, "n" * 200)
    assert decode_frame(long).bus == "n" * 200 and decode_frame(long).dlc == 64


def test_version_1_frames_still_decode():
    r = decode_frame(schemas.encode_can(42, 0x201, False, False, b"\x01\x02"))
    assert (r.bus_t_ns, r.id, r.data, r.dlc, r.remote, r.bus, r.host_t_ns) == (42, 0x201, b"\x01\x02", 2, False, "", 42)
    assert schemas.decode_can(schemas.encode_can(42, 0x201, False, True, b"")) == (42, 0x201, False, True, b"")


def _v1_log(path: Path) -> None:
    """An MCAP as version-1 mwov-hil wrote it: the 5-field CanFrame schema and its bytes."""
    fdp = descriptor_pb2.FileDescriptorProto(name="mwov_hil/hil_log.proto", package="hil", syntax="proto3")
    m = fdp.message_type.add(name="CanFrame")
    FDP = descriptor_pb2.FieldDescriptorProto
    for n, (name, t) in enumerate(
        [
            ("bus_t_ns", FDP.TYPE_FIXED64),
            ("id", FDP.TYPE_FIXED32),
            ("extended", FDP.TYPE_BOOL),
            ("tx", FDP.TYPE_BOOL),
            ("data", FDP.TYPE_BYTES),
        ],
        start=1,
    ):
        m.field.add(name=name, number=n, type=t, label=FDP.LABEL_OPTIONAL)
    data = descriptor_pb2.FileDescriptorSet(file=[fdp]).SerializeToString()
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile=ch.PROFILE, library="mwov-hil")
        sid = w.register_schema("hil.CanFrame", "protobuf", data)
        tx = w.register_channel(ch.CAN_TX, "protobuf", sid)
        rx = w.register_channel(ch.CAN_RX, "protobuf", sid)
        t = 1_700_000_000_000_000_000
        w.add_message(tx, t, schemas.encode_can(t, 0x001, False, True, b""), t)
        w.add_message(rx, t + 1000, schemas.encode_can(t + 1000, 0x009, False, False, bytes(8)), t + 1000)
        # another encoder's v1 bytes (a default field left out)
        cls = message_factory.GetMessageClass(_pool(fdp).FindMessageTypeByName("hil.CanFrame"))
        w.add_message(
            rx,
            t + 2000,
            cls(bus_t_ns=t + 2000, id=0x1ABCDE01, extended=True, data=b"\x07").SerializeToString(),
            t + 2000,
        )
        w.finish()


def _pool(fdp):
    p = descriptor_pool.DescriptorPool()
    p.Add(fdp)
    return p


def test_a_version_1_log_still_exports(tmp_path):
    p = tmp_path / "v1.mcap"
    _v1_log(p)
    out = io.StringIO()
    assert export_candump(p, out) == 3
    assert out.getvalue().splitlines() == [
        "(1700000000.000000) can0 001#",  # v1 logged a remote frame as an empty data frame: it stays one
        "(1700000000.000001) can0 009#0000000000000000",
        "(1700000000.000002) can0 1ABCDE01#07",
    ]


def _log_kinds(tmp_path: Path) -> Path:
    t = 1_700_000_000_000_000_000
    path, fd = create_log_path(tmp_path, "kinds", "c", t)
    rf = RunFile(path, fd, start_ns=t)
    for k, (cid, data, flags, dlc) in enumerate(KINDS):
        rf.can(t + k * 1000, cid, data, k % 2 == 0, None if k % 2 == 0 else t + k * 1000 - 7, flags, dlc, "fdbus")
    rf.finish()
    return path


def test_every_kind_of_frame_is_logged_and_exported_as_candump_writes_it(tmp_path):
    p = _log_kinds(tmp_path)
    recs = [r for _, r in can_records(p)]
    assert [(r.id, r.data, r.flags, r.dlc, r.bus) for r in recs] == [(c, d, f, n, "fdbus") for c, d, f, n in KINDS]
    assert [r.bus_stamped for r in recs] == [k % 2 == 1 for k in range(len(KINDS))]
    assert all(r.host_t_ns - r.bus_t_ns == (7 if r.bus_stamped else 0) for r in recs)
    assert read_summary(p).channels[1].metadata["schema_version"] == "2"
    out = io.StringIO()
    export_candump(p, out)
    lines = [x.split(" ", 2)[2] for x in out.getvalue().splitlines()]
    assert lines == ["123#DEADBEEF", "1ABCDE01#00", "001#R8", "001#R", "18FF0001#R3", "123#0001020304050607_C",
                     "055##3" + bytes(range(64)).hex().upper(), "056##0" + bytes(range(12)).hex().upper(),
                     "1F000000##1" + "00" * 20, "20000004#0004000000000000"]
    assert out.getvalue().split()[1] == "fdbus"  # the bus each frame was on names the interface


def test_candump_lines_parse_back_to_the_same_frame():
    for k, (cid, data, flags, dlc) in enumerate(KINDS):
        line = format_line(1_700_000_000_000_001_000 + k, "can1", cid, data, bool(flags & F_EXT), bool(flags & F_RTR),
                           bool(flags & F_ERR), bool(flags & F_FD), bool(flags & F_BRS), bool(flags & F_ESI), dlc, "T")
        f = parse_line(line)
        assert f is not None
        assert (f.can_id, f.data, f.remote, f.error, f.fd, f.brs, f.esi, f.dlc, f.channel, f.direction) == \
            (cid, data, bool(flags & F_RTR), bool(flags & F_ERR), bool(flags & F_FD), bool(flags & F_BRS),
             bool(flags & F_ESI), dlc, "can1", "T")
        assert f.t_ns == 1_700_000_000_000_001_000  # the format keeps microseconds
        assert format_line(f.t_ns, f.channel, f.can_id, f.data, f.extended, f.remote, f.error, f.fd, f.brs, f.esi,
                           f.dlc, f.direction) == line
    for bad in ("(1.0) can0 123#ABC", "(1.0) can0 12#00", "(1.0) can0 123##", "(1.0) can0 123#R9", "123#00",
                "(1.0) can0 123#" + "00" * 9, "(1.0) can0 123##0" + "00" * 9):
        with pytest.raises(ValueError):
            parse_line(bad)


def test_frame_io_logs_what_went_on_the_wire(base):
    """A remote frame is logged as one (with its DLC), a received FD frame with its flags, with the bus name
    and the kernel's receive stamp beside ours."""
    logged: list[tuple] = []
    host = can.Bus(interface="loopback", channel="wire", base_dir=base, fd=True)
    node = can.Bus(interface="loopback", channel="wire", base_dir=base, fd=True)
    try:
        fio = FrameIO(host, on_frame=lambda *a: logged.append(a))
        assert fio.request(0x001, 8)
        assert fio.send(0x00C, b"\x01\x02\x03\x04")
        got = [node.recv(1.0), node.recv(1.0)]
        assert got[0].is_remote_frame and got[0].dlc == 8 and not got[1].is_remote_frame
        node.send(can.Message(arbitration_id=0x055, data=bytes(range(48)), is_fd=True, bitrate_switch=True,
                              is_extended_id=False))
        node.send(can.Message(arbitration_id=0x020, is_error_frame=True, data=bytes(8), is_extended_id=False))
        deadline = time.monotonic() + 2
        rx: list[can.Message] = []
        while len(logged) < 4 and time.monotonic() < deadline:
            rx += fio.recv(0.1)
    finally:
        host.shutdown()
        node.shutdown()
    assert [(a[1], a[3], a[5], a[6], a[7]) for a in logged] == [
        (0x001, True, F_RTR, 8, "wire"), (0x00C, True, 0, 4, "wire"), (0x055, False, F_FD | F_BRS, 48, "wire"),
        (0x020, False, F_ERR, 8, "wire")]
    assert logged[0][2] == b"" and logged[0][4] is None  # no data; a sent frame has no bus stamp
    for a in logged[2:]:  # the kernel's stamp (when it was queued) and ours (when we read it), both wall clock
        assert a[4] is not None and 0 <= a[0] - a[4] < 5_000_000_000
    assert drive_io.F_RTR == schemas.F_RTR and drive_io.F_ESI == schemas.F_ESI and drive_io.F_ERR == schemas.F_ERR


@pytest.mark.parametrize("kind", ["thread", "process"])
def test_both_writers_keep_every_bit(tmp_path, kind):
    from mwov_hil.log.process_logger import open_process_run_log
    from mwov_hil.log.writer import open_run_log

    opener = open_run_log if kind == "thread" else open_process_run_log
    log = opener(tmp_path, scenario="s", controller="c", mode="hil", config={}, attachments={})
    t = time.time_ns()
    for k, (cid, data, flags, dlc) in enumerate(KINDS):
        log.can(t + k, cid, data, bool(k % 2), t + k - 3, flags, dlc, "bus-" + "x" * 60)
    s = log.close()
    recs = [r for _, r in can_records(Path(s.path))]
    # the ring's record holds 63 bytes of the bus name (a loopback channel has at most 64 characters)
    name = "bus-" + "x" * (60 if kind == "thread" else 59)
    assert [(r.id, r.data, r.flags, r.dlc, r.bus) for r in recs] == [(c, d, f, n, name) for c, d, f, n in KINDS]
    assert all(r.bus_stamped and r.host_t_ns - r.bus_t_ns == 3 for r in recs)


def test_an_odrive_run_exports_its_heartbeat_requests_as_remote_frames(tmp_path):
    import subprocess
    import sys

    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "mwov_hil",
            "run",
            "-i",
            "virtual",
            "--lockstep",
            "--drives",
            "odrive",
            "--duration",
            "0.2",
            "-q",
            "--log-dir",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 0, p.stderr
    log = next(tmp_path.glob("*.mcap"))
    out = io.StringIO()
    export_candump(log, out, direction=True)
    lines = out.getvalue().splitlines()
    remote = [x.split()[2] for x in lines if "#R" in x]
    # Heartbeat (cmd 0x01) requested of each of the four axes (node IDs 0..3 -> 0x001, 0x021, 0x041, 0x061)
    assert {f"{n << 5 | 0x01:03X}#R8" for n in range(4)} <= set(remote)
    assert all(x.endswith(" T") for x in lines if "#R" in x)  # sent by the host
    assert not any(x.split()[2] in ("001#", "021#", "041#", "061#") for x in lines)  # never an empty data frame


def test_frame_io_logs_every_kind_of_received_frame_with_its_flags():
    """The plain classic frame's short way through FrameIO.recv logs what the general way does: every flag
    combination python-can can hand over (BRS or ESI without FD too), on a bus with channel names."""
    chan = f"fio-{os.getpid()}"
    tx, rx = can.Bus(interface="virtual", channel=chan), can.Bus(interface="virtual", channel=chan)
    logged: list[tuple] = []
    try:
        fio = FrameIO(rx, on_frame=lambda *a: logged.append(a), taps={0x7F0: lambda m: logged.append(("tap",))})
        kinds = [dict(), dict(is_extended_id=True, arbitration_id=0x1234567), dict(is_fd=True, data=bytes(12)),
                 dict(is_fd=True, bitrate_switch=True), dict(bitrate_switch=True), dict(error_state_indicator=True),
                 dict(is_remote_frame=True, data=b"", dlc=4), dict(is_error_frame=True), dict(arbitration_id=0x7F0),
                 dict(data=b"")]
        sent = []
        for k in kinds:
            kw = dict(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False)
            kw.update(k)
            m = can.Message(**kw)
            tx.send(m)
            sent.append(m)
        got: list[can.Message] = []
        deadline = time.monotonic() + 2
        while len(logged) < len(kinds) + 1 and time.monotonic() < deadline:
            got += fio.recv(0.1)
    finally:
        tx.shutdown()
        rx.shutdown()
    frames = [a for a in logged if a != ("tap",)]
    assert ("tap",) in logged and len(frames) == len(kinds)
    for a, m in zip(frames, sent):
        flags = (F_EXT * m.is_extended_id | F_RTR * m.is_remote_frame | F_ERR * m.is_error_frame | F_FD * m.is_fd
                 | F_BRS * m.bitrate_switch | F_ESI * m.error_state_indicator)
        assert a[1:] == (m.arbitration_id, bytes(m.data), False, a[4], flags, m.dlc, chan)
        assert a[4] is None or isinstance(a[4], int)
    # the drive gets the data frames only (not the remote, error or 29-bit one, nor the tapped sideband)
    assert [m.arbitration_id for m in got] == [0x123] * 6
    assert fio.other_frames == 3 and fio.frames_rx == len(kinds)


@pytest.mark.parametrize("wait", [0.0, 0.3])
def test_frame_io_recv_frames_logs_taps_and_counts_as_recv(tmp_path, wait):
    """FrameIO.recv_frames on the loopback bus (plain classic frames as tuples, no Message) against FrameIO.recv
    on another member of the same channel: the same log records (but their host time), the same counters, the
    same tapped Messages, the drive's frames as (ID, data) of recv's Messages; every kind of frame."""
    base = str(tmp_path)
    tx = can.Bus(interface="loopback", channel="fb", base_dir=base, fd=True)
    r1 = can.Bus(interface="loopback", channel="fb", base_dir=base, fd=True)
    r2 = can.Bus(interface="loopback", channel="fb", base_dir=base, fd=True)
    logs: list[list[tuple]] = [[], []]
    tapped: list[list[can.Message]] = [[], []]
    try:
        ios = [FrameIO(r, on_frame=lambda *a, i=i: logs[i].append(a[1:]), taps={0x300: tapped[i].append})
               for i, r in enumerate((r1, r2))]
        assert ios[1]._raw is not None and ios[0].recv(0.0) == [] and ios[1].recv_frames(0.0) == []
        sent = [can.Message(arbitration_id=0x201, data=bytes(7), is_extended_id=False),
                can.Message(arbitration_id=0x300, data=bytes(range(8)), is_extended_id=False),
                can.Message(arbitration_id=0x1234567, data=b"\x01", is_extended_id=True),
                can.Message(arbitration_id=0x321, is_remote_frame=True, dlc=4, is_extended_id=False),
                can.Message(arbitration_id=0x5, is_error_frame=True, data=bytes(8), is_extended_id=False),
                can.Message(arbitration_id=0x203, data=bytes(range(12)), is_fd=True, bitrate_switch=True),
                can.Message(arbitration_id=0x204, data=bytes(8), dlc=12, is_extended_id=False, check=False),
                can.Message(arbitration_id=0x202, data=b"", is_extended_id=False),
                can.Message(arbitration_id=0x7FF, data=bytes(range(8)), is_extended_id=False)]
        for m in sent:
            tx.send(m)
        time.sleep(0.05)
        want = [(m.arbitration_id, bytes(m.data)) for m in ios[0].recv(wait)]
        got = ios[1].recv_frames(wait)
        deadline = time.monotonic() + 2
        while len(logs[1]) < len(logs[0]) and time.monotonic() < deadline:
            got += ios[1].recv_frames(0.1)
    finally:
        for b in (tx, r1, r2):
            b.shutdown()
    assert len(logs[0]) == len(sent)
    assert logs[1] == logs[0]
    assert got == want and all(type(d) is bytes for _i, d in got)
    assert [(m.arbitration_id, bytes(m.data), m.timestamp, m.is_rx, m.channel, m.dlc) for m in tapped[1]] == [
        (m.arbitration_id, bytes(m.data), m.timestamp, m.is_rx, m.channel, m.dlc) for m in tapped[0]] and tapped[0]
    assert ios[1].counters() == ios[0].counters()


def test_a_failing_receive_is_counted_and_said_sparingly(tmp_path):
    """A bus whose receive raises (a loopback member shut down under the reader) gives no frames: recv and
    recv_frames count each failure and say so at the 1st and 10th only, never raising into the loop."""
    bus = can.Bus(interface="loopback", channel="gone", base_dir=str(tmp_path))
    events: list[tuple[str, str]] = []
    fio = FrameIO(bus, on_event=lambda level, text: events.append((level, text)))
    assert fio._raw is not None  # the loopback bus's short path is the one under test for recv_frames
    bus.shutdown()
    for i in range(12):
        assert (fio.recv(0.0) if i % 2 else fio.recv_frames(0.0)) == []
    assert fio.recv_errors == 12 and fio.frames_rx == 0
    assert [level for level, _ in events] == ["error", "error"]
    assert events[0][1].startswith("CAN receive failed (1 so far): ") and "(10 so far)" in events[1][1]


def test_frame_io_recv_frames_hands_the_log_a_receive_at_once_with_the_same_records(tmp_path):
    """With the run log's ProcessRunLogger as sink, FrameIO.recv_frames gives a receive of plain classic frames to
    `can_rx_frames` in one call: the ring records equal those of the per-frame `can` path (another member, the
    batch switched off) but their host time, over cycles of plain frames, a tapped one, and other kinds of frame
    (which take the per-frame path); the counters equal; a sink replaced later is called, not the batch."""
    from mwov_hil.log.process_logger import F_CAN, T_CAN, ProcessRunLogger
    from mwov_hil.log.ring import Ring

    base = str(tmp_path)
    tx = can.Bus(interface="loopback", channel="bl", base_dir=base)
    buses = [can.Bus(interface="loopback", channel="bl", base_dir=base) for _ in range(2)]
    rings = [Ring.create() for _ in range(2)]
    tapped: list[list[int]] = [[], []]
    try:
        logs = [ProcessRunLogger(None, r, None) for r in rings]  # type: ignore[arg-type]  # (the put side only)
        ios = [FrameIO(b, on_frame=lg.can, taps={0x300: lambda m, i=i: tapped[i].append(m.arbitration_id)})
               for i, (b, lg) in enumerate(zip(buses, logs))]
        assert ios[0]._log_rx_batch is not None
        ios[1]._log_rx_batch = None
        for io_ in ios:
            assert io_.recv_frames(0.0) == []
        cycles = [[(0x201 + n, bytes([k, n]) * 3 + b"\x07") for n in range(4)] for k in range(6)]
        cycles[2].append((0x300, bytes(range(8))))  # tapped: the per-frame path
        cycles[4].insert(1, (0x1234567, b"\x01"))  # a 29-bit frame (a Message): the per-frame path
        cycles[5].append((0x202, b""))
        got: list[list[tuple[int, bytes]]] = [[], []]
        for frames in cycles:
            for cid, data in frames:
                tx.send(can.Message(arbitration_id=cid, data=data, is_extended_id=cid > 0x7FF))
            for i, io_ in enumerate(ios):
                got[i] += io_.recv_frames(0.0)
        calls = []
        ios[0].on_frame = lambda *a: calls.append(a)  # (as drives/streams.py wraps it)
        tx.send(can.Message(arbitration_id=0x203, data=bytes(7), is_extended_id=False))
        assert ios[0].recv_frames(0.0) == [(0x203, bytes(7))] and len(calls) == 1
        ios[0].on_frame = logs[0].can
        ios[1].recv_frames(0.0)
        records = []
        for r in rings:
            recs = [F_CAN.unpack_from(r.mm, off) for t, off in r.take() if t == T_CAN]
            records.append([rec[1:] for rec in recs])  # (but the host time)
        assert len(records[0]) == sum(len(c) for c in cycles) and records[0] == records[1][:len(records[0])]
        assert got[0] == got[1] and tapped[0] == tapped[1] == [0x300]
        c0, c1 = ios[0].counters(), ios[1].counters()
        assert c0 == c1 and c0["bits"] > 0 and c0["frames_rx"] == len(records[0]) + 1 == len(records[1])
    finally:
        for b in (tx, *buses):
            b.shutdown()
        for r in rings:
            r.close()
