"""RunLogger: every channel read back with the mcap reader and protobuf decoders, counts, drops, naming."""

import json
import struct
import math
import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from mwov_hil.log.reader import decode_cycles, load_run
from mwov_hil.log import LogError, open_run_log
from mwov_hil.log import channels as ch
from mwov_hil.log import schemas
from mwov_hil.records import CYCLE_FIELDS, CYCLE_INDEX
from mwov_hil.log.synthetic import cycle_values, run_synthetic

API_TOPICS = (ch.CAN_TX, ch.CAN_RX, ch.CONTROL, ch.WHEELS_COMMAND, ch.WHEELS_FEEDBACK, ch.POSE_TRUTH, ch.EVENTS)


def _decoded(path):
    out = {}
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, proto in r.iter_decoded_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((message, proto, schema.name))
        summary = r.get_summary()
        meta = {m.name: {k: json.loads(v) for k, v in m.metadata.items()} for m in r.iter_metadata()}
        att = {a.name: a.data for a in r.iter_attachments()}
    return out, summary, meta, att


@pytest.fixture(scope="module")
def synthetic_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("syn")
    log = open_run_log(d, "synthetic", "nnasmc", mode="hil", config={"rate_hz": 1000, "nested": {"a": [1, 2]}},
                       attachments={"mwov.dbc": b"VERSION \"\"\n", "case.toml": b"name = 'x'\n"})
    counts = run_synthetic(log, 2000, realtime=False)  # 2,000 cycles x 5 CAN frames
    log.set_summary({"frames": {"rx_rejected_crc": 3}, "diverged": False})
    res = log.close()
    return log.path, counts, res


def test_every_channel_reads_back_with_the_counts_logged(synthetic_log):
    path, counts, res = synthetic_log
    msgs, summary, meta, att = _decoded(path)
    expected = {ch.CAN_TX: 2000, ch.CAN_RX: 8000, ch.CONTROL: 2000, ch.WHEELS_COMMAND: 2000,
                ch.WHEELS_FEEDBACK: 2000, ch.POSE_TRUTH: 200, ch.EVENTS: 2,  # start, and the closing event
                ch.POSE_REFERENCE: 200, ch.POSE_ESTIMATE: 200, ch.TF: 200}  # derived poses and tf at 100 Hz
    assert {t: len(v) for t, v in msgs.items()} == expected
    assert counts["can_tx"] + counts["can_rx"] == 10000 and counts["cycle"] == 2000
    stats = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    assert stats == expected and res.messages_written == sum(expected.values()) and res.dropped == 0
    assert res.bytes == path.stat().st_size and res.error is None
    # schemas are protobuf FileDescriptorSets, decodable by mcap_protobuf
    assert {msgs[t][0][2] for t in expected} >= {"hil.CanFrame", "hil.ControlCycle", "foxglove.PoseInFrame"}
    # values
    c0 = msgs[ch.CONTROL][7][1]
    v = cycle_values(7)
    assert c0.cycle == 7 and c0.t_s == v[1] and list(c0.ref) == list(v[2:5]) and list(c0.u) == list(v[28:32])
    assert c0.compute_us == v[CYCLE_INDEX["compute_us"]]
    tx = msgs[ch.CAN_TX][3][1]
    assert tx.id == 0x100 and tx.tx and len(tx.data) == 8
    rx = msgs[ch.CAN_RX][5][1]
    assert rx.id in (0x201, 0x202, 0x203, 0x204) and not rx.tx and rx.bus_t_ns > 0
    fb = msgs[ch.WHEELS_FEEDBACK][9][1]
    assert list(fb.counter) == [9] * 4 and list(fb.angle_rad) == list(cycle_values(9)[8:12])
    assert list(msgs[ch.WHEELS_COMMAND][9][1].torque_nm) == list(cycle_values(9)[28:32])
    tr = msgs[ch.POSE_TRUTH][2][1]
    assert tr.frame_id == "odom" and math.isclose(tr.pose.position.x, cycle_values(20)[2] - 0.0005)
    assert msgs[ch.TF][0][1].child_frame_id == "base_link"
    ev = msgs[ch.EVENTS][0][1]
    assert ev.level == 2 and ev.message.startswith("synthetic run start | {")
    end = msgs[ch.EVENTS][-1][1]  # every log ends with how the run ended (this one set no stopped_by)
    assert end.level == 3 and end.message.startswith("run end: unknown | {") and '"cycles": 2000' in end.message
    # metadata and attachments
    assert meta["run"]["mode"] == "hil" and meta["run"]["scenario"] == "synthetic" and meta["run"]["has_nn"] is True
    assert meta["config"] == {"rate_hz": 1000, "nested": {"a": [1, 2]}}
    assert {"python", "numpy", "python-can", "cantools", "mcap", "rerun-sdk", "mwov-hil"} <= set(meta["versions"])
    assert set(meta["git"]) == {"revision", "dirty"}
    assert meta["summary"]["frames"] == {"rx_rejected_crc": 3} and meta["summary"]["log"]["dropped"] == 0
    assert meta["summary"]["log"]["channel_counts"][ch.CAN_RX] == 8000
    assert att == {"mwov.dbc": b"VERSION \"\"\n", "case.toml": b"name = 'x'\n"}


def test_load_run_gives_arrays_counts_and_events(synthetic_log):
    path, _, _ = synthetic_log
    run = load_run(path)
    assert run.cycles.shape == (2000, len(CYCLE_FIELDS))
    assert np.array_equal(run.cycles[1234], np.array(cycle_values(1234), dtype=float))
    assert run.truth.shape == (200, 4) and np.allclose(run.truth[:, 0], np.arange(200) * 0.01)
    assert run.counts[ch.CAN_TX] == 2000 and run.counts[ch.CAN_RX] == 8000
    assert [e.message for e in run.events] == ["synthetic run start", "run end: unknown"]
    assert run.events[0].fields["cycles"] == 2000 and run.events[1].fields == {"stopped_by": "unknown", "cycles": 2000}
    assert run.attachments == ["mwov.dbc", "case.toml"] and run.has_nn
    m = run.metrics()
    assert m["samples"] == 2000 and 0 < m["rmse_pos_m"] < 0.01


def test_fast_message_path_writes_the_same_bytes_as_mcap_add_message(tmp_path):
    from mwov_hil.log.run_file import RunFile, create_log_path

    blobs = []
    for fast in (True, False):
        path, fd = create_log_path(tmp_path / str(fast), "s", "c", 1_700_000_000_000_000_000)
        rf = RunFile(path, fd, start_ns=1_700_000_000_000_000_000, fast=fast)
        assert (rf._add == rf._w.add_message) is (not fast) and (rf._put_rec is None) is (not fast)
        for k in range(3000):
            t = 1_700_000_000_000_000_000 + k * 1_000_000
            rf.can(t, 0x100 + k % 7, bytes([k % 256]) * (k % 9), bool(k % 2), None)
            # every flag, both stamps, named buses, an FD frame, a DLC beyond the data (the fused record path)
            data = bytearray([k % 7]) * (k % 65 if k % 11 == 0 else 8)
            rf.can(t + 1, 0x1ABCDE0 + k % 3 if k % 5 == 0 else 0x201, data, k % 3 == 0, t - 7 if k % 2 else None,
                   k % 64 if k % 4 else -1, 12 if k % 13 == 0 else -1, ("run-a", "", "vcan0 x")[k % 3])
            rf.truth(t - 5, k * 1e-3, 1.0, 2.0, 0.5)
            rf.cycle(t, cycle_values(k))
            rf.wheel_command(t + 2, (0.5 * k, -1.0, 2.0, 3.0), (k, -k, 2**33 + k, 3.0)[k % 4])
            # the ring's tuples, a broadcast status, values the masks change, a numpy row
            fb = [((k, k + 1, 2, 3), (0, 1, 2, 3), (0, 0, -1, 5)), ((1, 2, 3, 4), 7, (0, 1, 2, 3)),
                  ((-1, 2**32 + 5, 0, 1), (1, 1, 1, 1), (2**31 + 1, -2**31 - 9, 0, 0)),
                  (np.arange(4, dtype=np.uint32), (0, 0, 0, 0), (1.0, 2.0, 3.0, 4.0))][k % 4]
            rf.wheel_feedback(t + 3, (0.1, 0.2, 0.3, k * 1e-3), (1.0, 2.0, 3.0, 4.0), *fb)
            if k % 97 == 0:
                rf.flush()
        rf.event(t, "info", "end")
        rf.finish()
        blobs.append(path.read_bytes())
    assert blobs[0] == blobs[1]
    with open(tmp_path / "True" / path.name, "rb") as f:
        s = make_reader(f).get_summary()
    assert s.statistics.message_count == 3000 * 6 + 300 * 3 + 1


def test_log_path_is_sanitised_and_never_overwritten(tmp_path):
    a = open_run_log(
        tmp_path, "my scenario/../x", "ctl 1", mode="sim", config={}, attachments={}, start_ns=1_700_000_000_000_000_000
    )
    b = open_run_log(
        tmp_path, "my scenario/../x", "ctl 1", mode="sim", config={}, attachments={}, start_ns=1_700_000_000_000_000_000
    )
    a.close(), b.close()
    assert a.path.name == "20231114T221320Z_my-scenario-.-x_ctl-1.mcap"
    assert b.path.name == "20231114T221320Z_my-scenario-.-x_ctl-1-1.mcap"
    assert a.path.parent == b.path.parent == tmp_path


def test_bad_mode_and_unwritable_dir_are_log_errors(tmp_path):
    with pytest.raises(LogError, match="unknown log mode 'lab'"):
        open_run_log(tmp_path, "s", "c", mode="lab", config={}, attachments={})
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(LogError, match="cannot create log directory"):
        open_run_log(blocker / "sub", "s", "c", mode="sim", config={}, attachments={})


def test_queue_overflow_drops_counts_and_never_blocks(tmp_path):
    log = open_run_log(tmp_path, "s", "c", mode="hil", config={}, attachments={}, max_queue=16)
    gate = threading.Event()
    real_can = log._file.can

    def stuck_can(*a):  # the writer thread stalls on its first frame, as on a hung disk
        gate.wait(30)
        real_can(*a)

    log._h_can = stuck_can
    calls = 10_000
    for k in range(calls):  # must return although nothing is being written
        log.can(k, 0x100, b"\x00" * 8, True)
    gate.set()
    log._h_can = real_can
    res = log.close()
    written = res.counts[ch.CAN_TX]
    assert res.dropped > 0 and written + res.dropped == calls
    assert res.dropped >= calls - 16 - 1
    msgs, _, meta, _ = _decoded(res.path)
    assert meta["summary"]["log"]["dropped"] == res.dropped
    warn = [m[1] for m in msgs[ch.EVENTS] if m[1].level == 3 and m[1].message.startswith("log queue full")]
    assert len(warn) == 1 and json.loads(warn[0].message.split(" | ", 1)[1])["dropped_total"] == res.dropped


def test_disk_error_stops_writing_counts_the_rest_and_never_blocks(tmp_path):
    import errno

    log = open_run_log(tmp_path, "s", "c", mode="hil", config={}, attachments={}, flush_interval_s=0.001)
    stream = log._file._stream

    def full(b):
        raise OSError(errno.ENOSPC, "No space left on device")

    stream.write = full  # the next chunk hits a full disk
    for k in range(3000):
        log.cycle(k, cycle_values(k))
    res = log.close()
    assert res.error == "write failed: No space left on device"
    assert res.messages_written + res.dropped >= 3000 and res.dropped > 0


def test_close_is_idempotent_and_later_records_are_not_written(tmp_path):
    log = open_run_log(tmp_path, "s", "c", mode="hil", config={}, attachments={})
    log.cycle(1, cycle_values(0))
    r1 = log.close()
    log.cycle(2, cycle_values(1))  # after close: counted, never queued
    r2 = log.close()
    assert r1 is r2 and r1.counts[ch.CONTROL] == 1
    with open(r1.path, "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == r1.messages_written


def test_malformed_record_is_skipped_with_one_error_event(tmp_path):
    log = open_run_log(tmp_path, "s", "c", mode="hil", config={}, attachments={})
    log.cycle(1, (1.0, 2.0))  # wrong length
    log.cycle(2, cycle_values(0))
    res = log.close()
    assert res.counts[ch.CONTROL] == 1 and res.counts[ch.EVENTS] == 2  # the error, then the closing event
    msgs, _, meta, _ = _decoded(res.path)
    assert msgs[ch.EVENTS][0][1].level == 4 and "malformed" in msgs[ch.EVENTS][0][1].message
    assert meta["summary"]["log"]["malformed"] == 1


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=60, deadline=None)
@given(st.lists(finite, min_size=len(CYCLE_FIELDS), max_size=len(CYCLE_FIELDS)),
       st.lists(st.integers(0, 2**32 - 1), min_size=9, max_size=9), st.integers(-2**31, 2**31 - 1),
       st.binary(max_size=64), st.integers(0, 2**29 - 1), st.integers(0, 2**63))
def test_fixed_layout_encoders_are_valid_protobuf(vals, u32, i32, data, can_id, t):
    m = schemas.CLASSES["ControlCycle"].FromString(schemas.CONTROL.encode(vals))
    assert m.t_s == vals[1] and list(m.fhat) == vals[36:40] and m.hold == vals[-1]
    # the fast reader and protobuf agree; a message with zeros omitted goes through the fallback
    for lay, flat in ((schemas.CONTROL, vals), (schemas.WHEEL_COMMAND, (*vals[:4], u32[8]))):  # the fused records
        assert lay.record_encoder(7)(t, t // 3, *flat) == struct.pack(
            schemas.MCAP_MESSAGE_HEAD, 5, 22 + lay.size, 7, 0, t, t // 3) + lay.encode(flat)
    assert schemas.frame_record(2, t, t, can_id, True, data, 5, None, "b") == struct.pack(
        schemas.MCAP_MESSAGE_HEAD, 5, 22 + len(schemas.encode_frame(t, can_id, True, data, 5, None, "b")), 2, 0, t, t
    ) + schemas.encode_frame(t, can_id, True, data, 5, None, "b")
    rows = decode_cycles([schemas.CONTROL.encode(vals)] * 2)
    assert rows.tolist() == [list(vals)] * 2
    assert decode_cycles([m.SerializeToString()]).tolist() == [list(vals)]
    fb = (*vals[:8], *u32[:4], *u32[4:8], i32, i32, -1, 0)
    f = schemas.CLASSES["WheelFeedback"].FromString(schemas.WHEEL_FEEDBACK.encode(fb))
    assert (
        list(f.velocity_rad_s) == vals[4:8] and list(f.status) == u32[4:8] and list(f.age_cycles) == [i32, i32, -1, 0]
    )
    c = schemas.CLASSES["WheelCommand"].FromString(schemas.WHEEL_COMMAND.encode((*vals[:4], u32[8])))
    assert list(c.torque_nm) == vals[:4] and c.counter == u32[8]
    b = schemas.encode_can(t, can_id, can_id > 0x7FF, True, data)
    cf = schemas.CLASSES["CanFrame"].FromString(b)
    assert (cf.bus_t_ns, cf.id, cf.extended, cf.tx, cf.data) == (t, can_id, can_id > 0x7FF, True, data)
    assert schemas.decode_can(b) == (t, can_id, can_id > 0x7FF, True, data)
    assert schemas.decode_can(cf.SerializeToString()) == (t, can_id, can_id > 0x7FF, True, data)


def test_docs_show_the_schemas_the_code_builds():
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "logging.md").read_text()
    assert schemas.proto_text() in doc
    for topic in ch.CHANNELS:
        assert f"`{topic}`" in doc


def test_a_batch_producers_writer_sleeps_until_woken_yet_keeps_its_flush_and_every_record(tmp_path):
    """idle_s (the log writer process): the idle thread waits for wake(), the next flush or idle_s. With idle_s
    far longer than the flush interval, the first chunk still reaches the file at the flush (not after idle_s),
    and every record is written, whether or not the last batch was announced."""
    import os
    import time as _time

    log = open_run_log(tmp_path, "case2", "nnasmc", mode="hil", config={}, attachments={}, idle_s=10.0,
                       flush_interval_s=0.05)
    with pytest.raises(LogError):
        open_run_log(tmp_path, "case2", "nnasmc", mode="hil", config={}, attachments={}, idle_s=0.0)
    for k in range(200):
        log.cycle(k * 1_000_000, cycle_values(k))
    log.wake()
    size0 = os.path.getsize(log.path)
    deadline = _time.monotonic() + 5.0  # (a writer that slept idle_s would not flush before 10 s)
    while os.path.getsize(log.path) == size0 and _time.monotonic() < deadline:
        _time.sleep(0.01)
    assert os.path.getsize(log.path) > size0  # the chunk closed at the flush
    for k in range(200, 300):  # the last batch without wake(): close() still writes it
        log.cycle(k * 1_000_000, cycle_values(k))
    res = log.close()
    assert res.error is None and res.dropped == 0
    assert res.counts[ch.CONTROL] == 300 and load_run(res.path).counts[ch.CONTROL] == 300


def test_message_index_pairs_added_in_batches_and_one_at_a_time_keep_their_order(tmp_path):
    """The chunk's message index holds a batch's pairs as arrays (`_fast_add_records`) and single pairs as tuples
    (`_fast_add_record`); mixed in one chunk, in either order, the file is mcap's own add_message's, byte for byte."""
    import io

    from mcap.writer import CompressionType, Writer

    from mwov_hil.log.run_file import _MSG_HEAD, INDEX_TYPES, _fast_add_record, _fast_add_records

    def writer(buf):
        w = Writer(buf, chunk_size=1 << 20, compression=CompressionType.ZSTD, index_types=INDEX_TYPES)
        w.start(profile="x", library="y")
        sid = w.register_schema(name="s", encoding="protobuf", data=b"")
        return w, [w.register_channel(f"/c{i}", "protobuf", sid) for i in range(3)]

    msgs = [(k % 3, 1_000 + 7 * k - (k % 5), bytes([k % 256]) * (k % 11)) for k in range(300)]
    ref, got = io.BytesIO(), io.BytesIO()
    w, cids = writer(ref)
    for i, (c, t, data) in enumerate(msgs):
        if i == 70:
            w.flush()  # (where the other closes its chunk)
        w.add_message(cids[c], t, data, t)
    w.finish()
    w, cids = writer(got)
    one, many = _fast_add_record(w, 1 << 20), _fast_add_records(w, 1 << 20)
    assert one is not None and many is not None
    rec = [_MSG_HEAD.pack(5, 22 + len(d), cids[c], 0, t, t) + d for c, t, d in msgs]
    k = 0
    for step, size in enumerate([40, 1, 1, 25, 3, 60, 1, 70, 99]):  # batches and single records in turn
        part = list(range(k, min(k + size, len(msgs))))
        if size == 1 or step % 4 == 2:
            for i in part:
                one(cids[msgs[i][0]], msgs[i][1], rec[i])
        else:
            many([cids[msgs[i][0]] for i in part], [msgs[i][1] for i in part], [rec[i] for i in part])
        k += size
        if k == 70:
            w.flush()  # (a chunk closes in the middle)
    assert k >= len(msgs)
    w.finish()
    assert got.getvalue() == ref.getvalue()
