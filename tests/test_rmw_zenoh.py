"""rmw_zenoh's wire conventions (service.ros2.rmw_zenoh) against the formats quoted from
ros2/rmw_zenoh ``docs/design.md`` (commit 2feea92b2e423b74ae2a4c0171c56ac851db45af) and its
source, then through real Zenoh sessions on tcp/127.0.0.1 (a free port per test, no
multicast scouting): a liveliness token read back by another session's liveliness query,
a sample's attachment decoded by another session's subscriber with zenoh-ext's own
deserializer."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import pytest
import zenoh
import zenoh.ext

from service.ros2 import rmw_zenoh as rz
from service.zenoh_config import session_config
from tests._helpers import REPO, loopback_endpoint, wait_until

pytestmark = pytest.mark.timeout(60)

#: std_msgs/msg/String's hash as design.md quotes it.
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
STRING = "std_msgs::msg::dds_::String_"
#: Any well-formed REP 2011 hash (the real LaserScan one is ros2msg's).
SOME_HASH = "RIHS01_" + "0123456789abcdef" * 4


# ------------------------------------------------------------------------- data keys

def test_data_keys_are_the_design_documents_examples():
    """design.md, "Topic and Service name mapping to Zenoh key expressions":
    "The format of key expressions for topics and services is:
    `<domain_id>/<fully_qualified_name>/<type_name>/<type_hash>`" and its examples
    "0/chatter/std_msgs::msg::dds_::String_/RIHS01_df66...1a18",
    "0/robot1/chatter/std_msgs::msg::dds_::String_/RIHS01_df66...1a18" ("`chatter` topic,
    using `/robot1` as a namespace") and "2/add_two_ints/example_interfaces::srv::dds_::
    AddTwoInts_/RIHS01_e118...c81a" (liveliness_utils.cpp TopicInfo: strip_slashes(name))."""
    chatter = rz.fully_qualified_name("chatter")
    assert chatter == "/chatter"
    assert rz.topic_key_expr(0, chatter, STRING, STRING_HASH) == (
        "0/chatter/std_msgs::msg::dds_::String_/"
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18")
    in_ns = rz.fully_qualified_name("chatter", "/robot1")
    assert in_ns == "/robot1/chatter"
    assert rz.topic_key_expr(0, in_ns, STRING, STRING_HASH) == (
        "0/robot1/chatter/std_msgs::msg::dds_::String_/"
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18")
    service_hash = "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a"
    assert rz.topic_key_expr(2, "/add_two_ints", "example_interfaces::srv::dds_::AddTwoInts_",
                             service_hash) == (
        "2/add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/" + service_hash)


def test_type_names_and_topic_names_as_ros_forms_them():
    """design.md: "`<type_name>` - The topic or service type name, as declared in DDS (e.g.:
    `std_msgs::msg::dds_::String_`)"; type_support_common.hpp _create_type_name:
    ``<namespace>::dds_::<Name>_``."""
    assert rz.dds_type_name("sensor_msgs/msg/LaserScan") == "sensor_msgs::msg::dds_::LaserScan_"
    assert rz.dds_type_name("visualization_msgs/msg/MarkerArray") == (
        "visualization_msgs::msg::dds_::MarkerArray_")
    assert rz.fully_qualified_name("/scan", "/robot1") == "/scan"
    assert rz.fully_qualified_name("laser/scan", "robot1/") == "/robot1/laser/scan"
    assert rz.fully_qualified_name("scan", "") == "/scan"
    for bad, call in [("sensor_msgs/LaserScan", lambda: rz.dds_type_name("sensor_msgs/LaserScan")),
                      ("~/scan", lambda: rz.fully_qualified_name("~/scan")),
                      ("scan/", lambda: rz.fully_qualified_name("scan/")),
                      ("2scan", lambda: rz.fully_qualified_name("2scan")),
                      ("/a//b", lambda: rz.check_namespace("/a//b")),
                      ("my-node", lambda: rz.check_node_name("my-node"))]:
        with pytest.raises(ValueError, match="accepted"):
            call()
        with pytest.raises(ValueError) as err:
            call()
        assert repr(bad) in str(err.value)
    with pytest.raises(ValueError, match="RIHS01_"):
        rz.topic_key_expr(0, "/scan", STRING, "RIHS01_DF66")
    with pytest.raises(ValueError, match="domain id"):
        rz.topic_key_expr(-1, "/scan", STRING, STRING_HASH)


# ------------------------------------------------------------------------- liveliness

def test_node_token_is_the_design_documents_listener():
    """design.md, "Graph Cache": "@ros2_lv/<domain_id>/<session_id>/<node_id>/<node_id>/
    <entity_kind>/<mangled_enclave>/<mangled_namespace>/<node_name>", "A mangled name is the
    name with each `/` characters replaced by `%`", "<mangled_enclave> - The mangled SROS
    enclave name (just `%` if not set)"; example "`listener` node":
    "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"."""
    assert rz.node_token_key_expr(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "listener") == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener")
    assert rz.node_token_key_expr(0, "ab", 3, "scanlines", namespace="/robot1/front") == (
        "@ros2_lv/0/ab/3/3/NN/%/%robot1%front/scanlines")


def test_endpoint_tokens_are_the_design_documents_talker_and_listener():
    """design.md, "Graph Cache": "@ros2_lv/<domain_id>/<session_id>/<node_id>/<entity_id>/
    <entity_kind>/<mangled_enclave>/<mangled_namespace>/<node_name>/<mangled_qualified_name>/
    <type_name>/<type_hash>/<qos>"; examples "`talker` node's publisher on `chatter` topic":
    ".../8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::
    String_/RIHS01_df66...1a18/::,7:,:,:,," and the listener's subscription ".../0/10/MS/...
    /::,10:,:,:,,". demo_nodes_cpp's talker publishes with QoS(7), its listener subscribes
    with QoS(10): RELIABLE, VOLATILE, KEEP_LAST (rmw_qos_profile_default)."""
    talker = rz.publisher_token_key_expr(2, "8b20917502ee955ac4476e0266340d5c", 0, 10, "talker",
                                         "/chatter", STRING, STRING_HASH, rz.QoS(depth=7))
    assert talker == (
        "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
        "std_msgs::msg::dds_::String_/"
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,")
    listener = rz.endpoint_token_key_expr(rz.EntityKind.SUBSCRIPTION, 2,
                                          "aac3178e146ba6f1fc6e6a4085e77f21", 0, 10, "listener",
                                          "/chatter", STRING, STRING_HASH, rz.DEFAULT_QOS)
    assert listener == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
        "std_msgs::msg::dds_::String_/"
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,10:,:,:,,")
    with pytest.raises(ValueError, match="node_token_key_expr"):
        rz.endpoint_token_key_expr(rz.EntityKind.NODE, 0, "ab", 0, 0, "n", "/t", STRING,
                                   STRING_HASH, rz.DEFAULT_QOS)


def test_a_publisher_entity_in_a_namespace_has_key_token_and_gid_that_agree():
    """The data key strips the leading '/', the token mangles it (design.md: "<mangled_
    qualified_name> - The mangled fully qualified name of the topic ... (i.e. including
    namespace, if any)"); the GID is the token's hash."""
    e = rz.publisher_entity(0, "fe2a52161de911b4fcd58a37e91706b5", 0, 1, "scanlines", "scan",
                            "sensor_msgs/msg/LaserScan", SOME_HASH, rz.SENSOR_DATA_QOS,
                            namespace="/robot1")
    assert e.key == f"0/robot1/scan/sensor_msgs::msg::dds_::LaserScan_/{SOME_HASH}"
    assert e.token == ("@ros2_lv/0/fe2a52161de911b4fcd58a37e91706b5/0/1/MP/%/%robot1/scanlines/"
                       f"%robot1%scan/sensor_msgs::msg::dds_::LaserScan_/{SOME_HASH}/2::,5:,:,:,,")
    assert e.gid == rz.entity_gid(e.token) and len(e.gid) == 16
    node = rz.node_entity(0, "fe2a52161de911b4fcd58a37e91706b5", 0, "scanlines", "/robot1")
    assert node.key is None and node.gid != e.gid


# ------------------------------------------------------------------------- QoS

@pytest.mark.parametrize(("qos", "text"), [
    # rmw_qos_profile_sensor_data: BEST_EFFORT (2), VOLATILE, KEEP_LAST 5.
    (rz.SENSOR_DATA_QOS, "2::,5:,:,:,,"),
    # Everything system default / unspecified: rmw_zenoh's own defaults, all fields empty.
    (rz.QoS(rz.Reliability.SYSTEM_DEFAULT, rz.Durability.SYSTEM_DEFAULT,
            rz.History.SYSTEM_DEFAULT, 0), "::,:,:,:,,"),
    # TRANSIENT_LOCAL (1), KEEP_ALL (2), depth 1, a 0.1 s deadline, a 2 s lifespan,
    # MANUAL_BY_TOPIC (3) with a 1.5 s lease.
    (rz.QoS(rz.Reliability.RELIABLE, rz.Durability.TRANSIENT_LOCAL, rz.History.KEEP_ALL, 1,
            deadline=(0, 100_000_000), lifespan=(2, 0),
            liveliness=rz.Liveliness.MANUAL_BY_TOPIC, liveliness_lease_duration=(1, 500_000_000)),
     ":1:2,1:0,100000000:2,0:3,1,500000000"),
])
def test_qos_strings_leave_rmw_zenohs_defaults_empty(qos, text):
    """liveliness_utils.cpp qos_to_keyexpr: reliability ':' durability ':' history ',' depth
    ':' deadline sec ',' nsec ':' lifespan sec ',' nsec ':' liveliness ',' lease sec ',' nsec,
    a field empty when equal to qos.cpp's default (RELIABLE, VOLATILE, KEEP_LAST, 42,
    RMW_DURATION_INFINITE, AUTOMATIC), after QoS::best_available_qos; keyexpr_to_qos reads
    it back."""
    assert rz.qos_key_expr(qos) == text
    assert rz.parse_qos_key_expr(text) == qos.adapted()
    assert rz.qos_key_expr(rz.parse_qos_key_expr(text)) == text


def test_a_malformed_qos_string_is_a_clear_error():
    for bad, words in [("::,7:,:,:", "expected"), ("9::,7:,:,:,,", "reliability 9"),
                       ("::,x:,:,:,,", "depth 'x'")]:
        with pytest.raises(ValueError, match=words):
            rz.parse_qos_key_expr(bad)


# ------------------------------------------------------------------------- GID, attachment

def test_the_gid_is_xxh3_128_low_half_first_little_endian():
    """liveliness_utils.cpp Entity::Entity: simplified_XXH3_128bits(liveliness_keyexpr_);
    memcpy(gid, &low64, 8); memcpy(gid + 8, &high64, 8). XXH3-128 of the empty input
    (xxHash's published value) is 0x99aa06d3014798d8_6001c324468d497f."""
    assert rz.entity_gid("") == (bytes.fromhex("6001c324468d497f")[::-1]
                                 + bytes.fromhex("99aa06d3014798d8")[::-1])
    a = rz.entity_gid("@ros2_lv/0/ab/0/0/NN/%/%/scanlines")
    assert len(a) == 16 and a != rz.entity_gid("@ros2_lv/0/ab/0/0/NN/%/%/scanlines2")


def test_the_attachment_is_the_design_documents_33_bytes_and_zenoh_ext_reads_it():
    """design.md, "Publishers": "8 bytes for the sequence number (int64_t), encoded as a
    little-endian", "8 bytes for the timestamp (number of ns since UNIX EPOCH as int64_t),
    encoded as a little-endian", "1 byte for the length of the publisher GID (currently always
    16)", "16 bytes for the publisher GID"; attachment_helpers.cpp serializes them with
    zenoh::ext::Serializer, so zenoh-ext's Python serializer makes the same bytes."""
    gid = bytes(range(0xA0, 0xB0))
    data = rz.encode_attachment(0x0102030405060708, -2, gid)
    assert len(data) == rz.ATTACHMENT_SIZE == 33
    assert data[:8] == bytes([8, 7, 6, 5, 4, 3, 2, 1])
    assert data[8:16] == b"\xfe" + b"\xff" * 7
    assert data[16] == 16 and data[17:] == gid
    ext = zenoh.ext.z_serialize((zenoh.ext.Int64(0x0102030405060708), zenoh.ext.Int64(-2), gid))
    assert ext.to_bytes() == data
    assert rz.decode_attachment(data) == rz.Attachment(0x0102030405060708, -2, gid)
    with pytest.raises(ValueError, match="32 bytes; expected 33"):
        rz.decode_attachment(data[:-1])
    with pytest.raises(ValueError, match="GID length 15"):
        rz.decode_attachment(data[:16] + b"\x0f" + data[17:])
    with pytest.raises(ValueError, match="accepted: 16"):
        rz.encode_attachment(1, 0, gid[:8])


# ------------------------------------------------------------------------- real sessions

@pytest.fixture
def two_sessions():
    """A listening session and another connected to it, both on one free loopback port."""
    endpoint = loopback_endpoint()
    a = zenoh.open(session_config(listen=[endpoint]))
    b = zenoh.open(session_config(listen=[], connect=[endpoint]))
    try:
        yield a, b
    finally:
        b.close()
        a.close()


def _tokens(session, selector: str) -> list[str]:
    replies = session.liveliness().get(selector, timeout=2.0)
    return [str(r.ok.key_expr) for r in replies if r.ok is not None]


def test_a_liveliness_token_is_read_back_by_another_sessions_query(two_sessions):
    """The node and publisher tokens made with session A's own zid, declared on A, are found
    by B's liveliness query on ``@ros2_lv/<domain>/**`` (what rmw_zenoh's graph cache asks:
    liveliness_utils.cpp subscription_token) and split back into their parts."""
    a, b = two_sessions
    zid = str(a.info.zid())
    node = rz.node_entity(7, zid, 0, "scanlines", "/robot1")
    pub = rz.publisher_entity(7, zid, 0, 1, "scanlines", "scan", "sensor_msgs/msg/LaserScan",
                              SOME_HASH, rz.SENSOR_DATA_QOS, "/robot1")
    tokens = [a.liveliness().declare_token(node.token), a.liveliness().declare_token(pub.token)]
    assert wait_until(lambda: set(_tokens(b, "@ros2_lv/7/**")) == {node.token, pub.token},
                      timeout=20)
    assert sorted(_tokens(b, "@ros2_lv/7/**")) == sorted([node.token, pub.token])
    parts = pub.token.split("/")
    assert parts[:9] == ["@ros2_lv", "7", zid, "0", "1", "MP", "%", "%robot1", "scanlines"]
    assert rz.parse_qos_key_expr(parts[12]) == rz.SENSOR_DATA_QOS.adapted()
    assert _tokens(b, "@ros2_lv/0/**") == []  # another domain sees nothing
    for t in tokens:
        t.undeclare()


def test_a_sample_on_the_data_key_carries_an_attachment_another_session_decodes(two_sessions):
    """A publishes on the data key with the attachment (sequence 1, the wall clock in ns,
    the publisher's GID); B's subscriber on ``<domain>/**`` gets the payload and decodes the
    attachment both with zenoh-ext's deserializer and with decode_attachment."""
    a, b = two_sessions
    pub_entity = rz.publisher_entity(0, str(a.info.zid()), 0, 1, "scanlines", "scan",
                                     "sensor_msgs/msg/LaserScan", SOME_HASH, rz.SENSOR_DATA_QOS)
    got: list[zenoh.Sample] = []
    arrived = threading.Event()

    def on_sample(sample):
        got.append(sample)
        arrived.set()

    sub = b.declare_subscriber("0/**", on_sample)
    publisher = a.declare_publisher(pub_entity.key)
    assert wait_until(lambda: publisher.matching_status.matching, timeout=20)
    stamp = time.time_ns()
    payload = b"\x00\x01\x00\x00scan"  # CDR little-endian header and some bytes
    publisher.put(payload, attachment=rz.encode_attachment(1, stamp, pub_entity.gid))
    assert arrived.wait(20)
    (sample,) = got
    assert str(sample.key_expr) == pub_entity.key
    assert sample.payload.to_bytes() == payload
    seq, ts, gid = zenoh.ext.z_deserialize(tuple[zenoh.ext.Int64, zenoh.ext.Int64, bytes],
                                           sample.attachment)
    assert (seq, ts, gid) == (1, stamp, pub_entity.gid)
    assert rz.decode_attachment(sample.attachment.to_bytes()) == rz.Attachment(
        1, stamp, pub_entity.gid)
    sub.undeclare()
    publisher.undeclare()


#: Another process's view: connect to argv[1], print the tokens its liveliness query on
#: argv[2] finds once it finds argv[3] of them, subscribe to argv[4], say so, and print the
#: first sample's key and its attachment as zenoh-ext deserializes it; one JSON line each.
OTHER_PROCESS = r"""
import json, sys, threading, time, zenoh, zenoh.ext
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("scouting/gossip/enabled", "false")
conf.insert_json5("listen/endpoints", "[]")
conf.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
s = zenoh.open(conf)
found, deadline = [], time.monotonic() + 30
while len(found) < int(sys.argv[3]) and time.monotonic() < deadline:
    found = sorted(str(r.ok.key_expr) for r in s.liveliness().get(sys.argv[2], timeout=2.0)
                   if r.ok is not None)
print(json.dumps({"tokens": found}), flush=True)
got, done = [], threading.Event()
def on(sample):
    seq, ts, gid = zenoh.ext.z_deserialize(tuple[zenoh.ext.Int64, zenoh.ext.Int64, bytes],
                                           sample.attachment)
    got.append({"key": str(sample.key_expr), "seq": seq, "ts": ts, "gid": gid.hex()})
    done.set()
sub = s.declare_subscriber(sys.argv[4], on)
print(json.dumps({"subscribed": True}), flush=True)
done.wait(30)
print(json.dumps(got[0] if got else {}), flush=True)
s.close()
"""


def test_another_process_sees_the_tokens_and_decodes_the_attachment():
    """What issue 11 checks: a liveliness query and a subscriber in another process (its
    own Zenoh session, zenoh-ext's own deserializer) find the node and publisher tokens
    and read the sample's attachment as rmw_zenoh writes it."""
    endpoint = loopback_endpoint()
    with zenoh.open(session_config(listen=[endpoint])) as a:
        zid = str(a.info.zid())
        node = rz.node_entity(0, zid, 0, "scanlines")
        pub = rz.publisher_entity(0, zid, 0, 1, "scanlines", "scan", "sensor_msgs/msg/LaserScan",
                                  SOME_HASH, rz.SENSOR_DATA_QOS)
        tokens = [a.liveliness().declare_token(node.token), a.liveliness().declare_token(pub.token)]
        publisher = a.declare_publisher(pub.key)
        proc = subprocess.Popen([sys.executable, "-c", OTHER_PROCESS, endpoint, "@ros2_lv/0/**",
                                 "2", "0/**"], stdout=subprocess.PIPE, text=True, cwd=REPO)
        try:
            assert json.loads(proc.stdout.readline()) == {"tokens": sorted([node.token,
                                                                            pub.token])}
            assert json.loads(proc.stdout.readline()) == {"subscribed": True}
            assert wait_until(lambda: publisher.matching_status.matching, timeout=20)
            stamp = time.time_ns()
            publisher.put(b"\x00\x01\x00\x00", attachment=rz.encode_attachment(1, stamp, pub.gid))
            assert json.loads(proc.stdout.readline()) == {"key": pub.key, "seq": 1, "ts": stamp,
                                                          "gid": pub.gid.hex()}
            assert proc.wait(20) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
        for t in tokens:
            t.undeclare()
        publisher.undeclare()
