"""--ros2: what scanlines publishes the rmw_zenoh way, checked with code that is not
scanlines': a Zenoh subscriber and liveliness query in another process
(tests/ros2_probe.py), mcap-ros2-support's CDR decoder, zenoh-ext's deserializer; real
sessions on tcp/127.0.0.1, a free port per test, no scouting."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading

import numpy as np
import pytest
import xxhash
import zenoh
import zenoh.ext

from mapping import extract_lines
from service.config import ConfigError, from_sources, load_toml
from service.ros2.rmw_zenoh import decode_attachment
from service.ros2.typehash import type_hash
from service.sinks import ScanStats
from service.sinks.ros2_sink import Ros2Sink
from service.sinks.zenoh_sink import ZenohSink
from service.zenoh_config import session_config
from tests._helpers import REPO, cli, daemon, loopback_endpoint, terminate, wait_until
from tests.test_ros2_cdr import room_scan

pytestmark = pytest.mark.timeout(120)

SCAN_HASH = type_hash("sensor_msgs/msg/LaserScan")
LINES_HASH = type_hash("visualization_msgs/msg/MarkerArray")
STATS = ScanStats(processing_s=0.001, received=0.0, n_lines=0)


def gid_of(token: str) -> str:
    """The GID rmw_zenoh derives from a token, computed here with xxhash directly."""
    return xxhash.xxh3_128_intdigest(token.encode()).to_bytes(16, "little").hex()


def probe(endpoint: str, domain: int, n: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(REPO / "tests" / "ros2_probe.py"), endpoint,
                             str(domain), str(n)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=REPO)


def test_a_ros2_tool_in_another_process_sees_the_node_topics_and_messages():
    endpoint, domain = loopback_endpoint(), 7
    with daemon("--rerun", "off", "--listen", endpoint, "--variant", "180/1", "--ros2",
                "--ros2-domain", str(domain), "--ros2-namespace", "robot1",
                "--frame-id", "base_laser", "--ros2-lines-topic", "/scan_lines") as proc:
        assert wait_until(lambda: any("ros2: node /robot1/scanlines" in line
                                      for line in proc.output), timeout=60), proc.output
        tool = probe(endpoint, domain, 5)
        first = json.loads(tool.stdout.readline() or "{}")
        assert "tokens" in first, (first, tool.stderr.read() if tool.poll() is not None else "")
        assert terminate(proc) == 0, proc.output
        left = json.loads(tool.stdout.readline() or "{}")
        tool.wait(30)
    assert "ros2 delivered" in "".join(proc.output)

    tokens = first["tokens"]
    assert len(tokens) == 3, tokens
    zid = tokens[0].split("/")[2]
    node = f"@ros2_lv/{domain}/{zid}/0/0/NN/%/%robot1/scanlines"
    scan_pub = (f"@ros2_lv/{domain}/{zid}/0/1/MP/%/%robot1/scanlines/%robot1%scan/"
                f"sensor_msgs::msg::dds_::LaserScan_/{SCAN_HASH}/2::,5:,:,:,,")
    lines_pub = (f"@ros2_lv/{domain}/{zid}/0/2/MP/%/%robot1/scanlines/%scan_lines/"
                 f"visualization_msgs::msg::dds_::MarkerArray_/{LINES_HASH}/::,10:,:,:,,")
    assert sorted(tokens) == sorted([node, scan_pub, lines_pub])
    assert left == {"left": node}  # the node left the graph on SIGTERM

    scans, arrays = first["scan"], first["lines"]
    assert len(scans) == len(arrays) == 5
    for got, pub in ((scans, scan_pub), (arrays, lines_pub)):
        seqs = [m["sequence"] for m in got]
        assert seqs[0] >= 1 and seqs == list(range(seqs[0], seqs[0] + len(seqs)))
        assert {m["gid"] for m in got} == {gid_of(pub)}
    for m in scans:
        assert m["key"] == f"{domain}/robot1/scan/sensor_msgs::msg::dds_::LaserScan_/{SCAN_HASH}"
        assert m["frame_id"] == "base_laser" and m["n_ranges"] == 181
        assert m["angle_min"] == pytest.approx(-math.pi / 2)
        assert m["angle_max"] == pytest.approx(math.pi / 2)
        assert m["angle_increment"] == pytest.approx(math.radians(1))
        # header.stamp and the attachment's source timestamp: the same host timestamp (a
        # float64 of seconds: the two roundings to ns may differ by well under 1 us)
        assert abs(m["sec"] * 10**9 + m["nanosec"] - m["stamp_ns"]) < 1000
    by_seq = {m["sequence"]: m for m in scans}
    for m in arrays:
        assert m["key"] == (f"{domain}/scan_lines/visualization_msgs::msg::dds_::MarkerArray_/"
                            f"{LINES_HASH}")
        first_marker, *lines = m["markers"]
        assert (first_marker["action"], first_marker["ns"]) == (3, "scanlines")  # DELETEALL
        assert lines, "the emulator's room has walls"
        ids = [x["id"] for x in lines]  # the lines' track ids (tracking is on by default)
        assert len(set(ids)) == len(ids) and min(ids) >= 0
        for x in lines:
            assert (x["type"], x["action"], x["frame_id"]) == (5, 0, "base_laser")  # LINE_LIST
            assert len(x["points"]) >= 2 and len(x["points"]) % 2 == 0
        if m["sequence"] in by_seq:  # the same scan: the same source timestamp
            assert m["stamp_ns"] == by_seq[m["sequence"]]["stamp_ns"]
    # the emulator's room does not change: its walls keep their marker ids from scan to scan
    marker_ids = [{x["id"] for x in m["markers"][1:]} for m in arrays]
    assert set.intersection(*marker_ids), marker_ids


def test_sequence_numbers_start_at_1_per_publisher_and_close_removes_the_tokens():
    endpoint = loopback_endpoint()
    zsink = ZenohSink(session_config(listen=[endpoint]))
    zsink.open()
    sink = Ros2Sink(lambda: zsink.session, domain_id=3, node_name="front")
    got: dict[str, list] = {"scan": [], "lines": []}
    lock = threading.Lock()

    def on(sample: zenoh.Sample) -> None:
        name = "scan" if "LaserScan" in str(sample.key_expr) else "lines"
        seq, stamp, gid = zenoh.ext.z_deserialize(
            tuple[zenoh.ext.Int64, zenoh.ext.Int64, bytes], sample.attachment)
        with lock:
            got[name].append((int(seq), int(stamp), bytes(gid), sample.payload.to_bytes()))

    try:
        # A subscriber on the same session is matched at once (local delivery).
        sub = zsink.session.declare_subscriber("3/**", on)
        sink.open()
        scan = room_scan("180/0.5")
        lines = extract_lines(scan.ranges, scan.angles, "iepf", seed=1)
        for _ in range(3):
            sink.publish(scan, lines, STATS)
        assert wait_until(lambda: len(got["scan"]) == 3 and len(got["lines"]) == 3)
        tokens = [str(r.ok.key_expr) for r in zsink.session.liveliness().get("@ros2_lv/3/**",
                                                                          timeout=5) if r.ok]
        assert len(tokens) == 3
        sink.close()
        after = [r for r in zsink.session.liveliness().get("@ros2_lv/3/**", timeout=5) if r.ok]
        sub.undeclare()
    finally:
        sink.close()
        zsink.close()
    assert after == []
    stamp_ns = round(scan.timestamp * 1e9)
    for name, entity in (("scan", "0/1/MP"), ("lines", "0/2/MP")):
        token = next(t for t in tokens if f"/{entity}/" in t)
        assert [s[0] for s in got[name]] == [1, 2, 3]
        assert {(s[1], s[2]) for s in got[name]} == {(stamp_ns, bytes.fromhex(gid_of(token)))}
        # ours agrees with zenoh-ext's deserializer
        assert decode_attachment(bytes(zenoh.ext.z_serialize(
            (zenoh.ext.Int64(1), zenoh.ext.Int64(stamp_ns),
             bytes.fromhex(gid_of(token)))).to_bytes())).sequence_number == 1
    assert np.frombuffer(got["scan"][0][3][:4], np.uint8).tolist() == [0, 1, 0, 0]  # CDR_LE


@pytest.mark.parametrize("flag, value, accepted", [
    ("--ros2-domain", "233", "accepted: an integer 0..232"),
    ("--ros2-domain", "-1", "accepted: an integer 0..232"),
    ("--ros2-node", "2d", "accepted: letters, digits and '_'"),
    ("--ros2-namespace", "/a//b", "accepted: '/' or '/a/b'"),
    ("--ros2-scan-topic", "~/scan", "accepted: 'scan', 'a/scan' or '/a/scan'"),
    ("--ros2-lines-topic", "li nes", "accepted: 'scan', 'a/scan' or '/a/scan'"),
])
def test_bad_ros2_options_exit_2_naming_the_option(flag, value, accepted):
    r = cli("run", "--rerun", "off", f"{flag}={value}", timeout=30)
    assert r.returncode == 2, r
    assert f"{flag}: invalid value {value!r}" in r.stderr and accepted in r.stderr, r.stderr


def test_ros2_is_a_switch_that_takes_no_value_so_replay_keeps_its_file():
    from service.cli import build_parser

    args = build_parser().parse_args(["replay", "--ros2", "log.clf"])
    assert (args.ros2, args.file) == (True, "log.clf")
    assert build_parser().parse_args(["replay", "log.clf", "--no-ros2"]).ros2 is False
    assert build_parser().parse_args(["run"]).ros2 is None  # unset: the TOML file may set it
    r = cli("run", "--rerun", "off", "--ros2=maybe", timeout=30)
    assert r.returncode == 2 and "--ros2" in r.stderr, r


def test_the_toml_keys_set_the_ros2_options(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text('ros2 = true\nros2-domain = 42\nros2_node = "front"\nros2-namespace = "robot1"\n'
                 'ros2-scan-topic = "front/scan"\nros2-lines-topic = "/lines"\n')
    cfg = from_sources(file_values=load_toml(f))
    assert (cfg.ros2, cfg.ros2_domain, cfg.ros2_node, cfg.ros2_namespace, cfg.ros2_scan_topic,
            cfg.ros2_lines_topic) == (True, 42, "front", "/robot1", "front/scan", "/lines")
    default = from_sources()
    assert (default.ros2, default.ros2_domain, default.ros2_node, default.ros2_namespace,
            default.ros2_scan_topic, default.ros2_lines_topic) == (
        False, 0, "scanlines", "/", "scan", "lines")
    f.write_text("ros2 = 1\n")
    with pytest.raises(ConfigError, match=r"ros2 = 1 is an integer; accepted: true or false"):
        load_toml(f)
    f.write_text('ros2-domain = "7"\n')
    with pytest.raises(ConfigError, match=r"ros2-domain = \"7\" is a string; accepted: an integer"):
        load_toml(f)
    f.write_text("ros2-domain = 300\n")
    with pytest.raises(ConfigError, match=r"--ros2-domain: invalid value 300; accepted: an "
                                          r"integer 0\.\.232"):
        from_sources(file_values=load_toml(f))
