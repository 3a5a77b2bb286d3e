"""--mcap: the MCAP recording, read back with the `mcap` reader and decoded with
mcap-ros2-support's decoder (not scanlines' code)."""

import argparse
import json
import re

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from service.config import ConfigError, from_sources, load_toml
from service.ros2.cdr import split_time
from service.sinks import ScanStats
from service.sinks.mcap_sink import LINES_JSON_SCHEMA, McapSink
from tests._helpers import cli, daemon, free_port, terminate, wait_until
from tests.test_ros2_cdr import room_scan


def read_mcap(path):
    """(summary, [(topic, schema encoding, log_time, decoded message or JSON dict)])."""
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        out = []
        for schema, channel, message, decoded in reader.iter_decoded_messages(
                topics=["/scan", "/lines"]):
            out.append((channel.topic, schema.encoding, message.log_time, decoded))
        fh.seek(0)
        reader = make_reader(fh)
        for schema, channel, message in reader.iter_messages(topics=["scanlines/lms0/lines"]):
            out.append((channel.topic, schema.encoding, message.log_time, json.loads(message.data)))
    return summary, out


def test_replay_terminated_with_sigterm_leaves_a_complete_file(tmp_path, shared_data):
    path = tmp_path / "run.mcap"
    with daemon(str(shared_data / "lms200-real-38400.bin"), "--speed", "1", "--rerun", "off",
                "--listen", f"tcp/127.0.0.1:{free_port()}", "--mcap", str(path),
                "--status-interval", "0.2", command="replay") as proc:
        # a status line with scans in it: the recording is under way (mid-file at 1x speed)
        assert wait_until(lambda: any(re.search(r"status lms0: [1-9][\d.]* scans/s", line)
                                      for line in proc.output), timeout=60), proc.output
        assert terminate(proc) == 0, proc.output
    text = "".join(proc.output)
    delivered = int(re.search(r"mcap delivered (\d+), failed 0, dropped 0", text).group(1))
    assert 0 < delivered < 227, text  # stopped mid-file
    assert "mcap: recording /scan (sensor_msgs/msg/LaserScan)" in text

    summary, messages = read_mcap(path)  # the reader needs the summary and footer
    topics = {c.topic: (c.message_encoding, summary.schemas[c.schema_id])
              for c in summary.channels.values()}
    assert {t: (enc, s.name, s.encoding) for t, (enc, s) in topics.items()} == {
        "/scan": ("cdr", "sensor_msgs/msg/LaserScan", "ros2msg"),
        "/lines": ("cdr", "visualization_msgs/msg/MarkerArray", "ros2msg"),
        "scanlines/lms0/lines": ("json", "scanlines/lines/v1", "jsonschema"),
    }
    assert json.loads(topics["scanlines/lms0/lines"][1].data) == LINES_JSON_SCHEMA
    counts = {summary.channels[i].topic: n for i, n in summary.statistics.channel_message_counts.items()}
    assert counts == {"/scan": delivered, "/lines": delivered, "scanlines/lms0/lines": delivered}

    scans = [m for m in messages if m[0] == "/scan"]
    markers = [m for m in messages if m[0] == "/lines"]
    native = [m for m in messages if m[0] == "scanlines/lms0/lines"]
    assert len(scans) == len(markers) == len(native) == delivered
    for (_, _, log_time, scan), (_, _, marker_time, array), (_, _, json_time, lines) in zip(
            scans, markers, native, strict=True):
        assert log_time == marker_time == json_time == round(lines["stamp"] * 1e9)
        assert (scan.header.stamp.sec, scan.header.stamp.nanosec) == split_time(lines["stamp"])
        assert scan.header.frame_id == "laser" and len(scan.ranges) == lines["n_readings"] == 361
        assert array.markers[0].action == 3  # DELETEALL
        # marker ids: the lines' track ids (tracking is on by default), else their index
        assert [m.id for m in array.markers[1:]] == [ln.get("track", ln["id"]) for ln in lines["lines"]]
        assert all("track" in ln for ln in lines["lines"])
        for marker, line in zip(array.markers[1:], lines["lines"], strict=True):
            got = np.array([(p.x, p.y) for p in marker.points])
            want = np.array([(y, -x) for seg in line["segments"] for x, y in seg])
            np.testing.assert_allclose(got, want, atol=1e-6)  # the JSON rounds to 1 um
    assert [m[3]["sequence"] for m in native] == sorted(m[3]["sequence"] for m in native)


def test_chunks_reach_the_disk_while_recording(tmp_path):
    """Memory stays bounded: full chunks are written out as the run goes, not at the end."""
    path = tmp_path / "long.mcap"
    sink = McapSink(path, chunk_size=16 * 1024)
    sink.open()
    scan = room_scan("180/0.5")
    sizes = []
    for _ in range(200):
        sink.publish(scan, [], ScanStats(0.001, 0.0, 0))
        sizes.append(path.stat().st_size)
    sink.close()
    final = path.stat().st_size
    # it grew all along, chunk by chunk; close adds the last chunk, the indexes and the footer
    assert sizes[19] < sizes[99] < sizes[-1] and len(set(sizes)) > 10
    assert sizes[-1] > 0.5 * final
    summary, messages = read_mcap(path)
    assert summary.statistics.message_count == 600 and len(summary.chunk_indexes) > 10


def test_a_reopen_keeps_what_was_recorded(tmp_path):
    path = tmp_path / "run.mcap"
    sink = McapSink(path)
    scan = room_scan()
    for _ in range(2):
        sink.open()
        sink.publish(scan, [], ScanStats(0.001, 0.0, 0))
        sink.close()
    assert sink.paths == [path, tmp_path / "run.2.mcap"]
    for p in sink.paths:
        assert read_mcap(p)[0].statistics.message_count == 3


def test_mcap_and_frame_id_from_the_toml_file(tmp_path):
    toml = tmp_path / "robot.toml"
    toml.write_text(f'mcap = "{tmp_path / "front.mcap"}"\nframe-id = "front_laser"\n')
    cfg = from_sources(file_values=load_toml(toml))
    assert (cfg.mcap, cfg.frame_id) == (str(tmp_path / "front.mcap"), "front_laser")
    assert from_sources().mcap is None and from_sources().frame_id == "laser"


@pytest.mark.parametrize("flag, value, message", [
    ("--mcap", "/nonexistent-dir/run.mcap", "--mcap: folder not found: /nonexistent-dir"),
    ("--mcap", "/tmp", "--mcap: /tmp is a directory; accepted: a file to write"),
    ("--frame-id", "/laser", "--frame-id: invalid value '/laser'; accepted: a tf frame name"),
])
def test_a_bad_value_names_the_option(flag, value, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        from_sources(file_values=None, args=argparse.Namespace(
            **{flag[2:].replace("-", "_"): value}))
    proc = cli("run", flag, value, "--rerun", "off", timeout=60)
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr
