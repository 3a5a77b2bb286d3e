"""RIHS01 type hashes computed from scanlines' message definitions, against the values ROS 2's
own generator (rosidl) published for the same types."""

import hashlib
import json
import re

import pytest

from service.ros2.messages import DEFINITIONS, LASER_SCAN, MARKER_ARRAY
from service.ros2.typehash import hashable_description, hashable_text, type_hash

# Where each value comes from (rosidl_generator_c output committed to public repositories):
#  [A] micro-ROS/micro_ros_arduino @42c982c98ad111fb6d052b88fefe6c3d98c8dc94,
#      src/sensor_msgs/msg/detail/laser_scan__struct.h, src/std_msgs/msg/detail/header__struct.h,
#      src/visualization_msgs/msg/detail/marker_array__struct.h (`..._TYPE_HASH = {1, {...}}`)
#  [B] hpmicro/hpm_sdk @a52d08d1e9d28026c61f497eceb81f53a6786c35, middleware/microros/kilted/
#      include/visualization_msgs/visualization_msgs/msg/detail/marker__description.c: the
#      Marker's hash and the `..._EXPECTED_HASH` of every type it refers to (Kilted's Marker
#      adds only the constant ARROW_STRIP to Jazzy's; constants are not hashed).
PUBLISHED = {
    "sensor_msgs/msg/LaserScan":  # [A]
        "RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828",
    "std_msgs/msg/Header":  # [A], [B]
        "RIHS01_f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17701b1cb597ce6a01",
    "visualization_msgs/msg/MarkerArray":  # [A]
        "RIHS01_86cb8800b6fb05b5eff1abd7a56f62a5641d3ae9a1c29e78e67e704f1d067dcf",
    "visualization_msgs/msg/Marker":  # [B]
        "RIHS01_45b13ccf791f225962bf74e746f9644518855d783a6f42ba0cc14fde2b4f3ce0",
    "builtin_interfaces/msg/Duration":  # [B]
        "RIHS01_e8d009f659816f758b75334ee1a9ca5b5c0b859843261f14c7f937349599d93b",
    "builtin_interfaces/msg/Time":  # [B]
        "RIHS01_b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197",
    "geometry_msgs/msg/Point":  # [B]
        "RIHS01_6963084842a9b04494d6b2941d11444708d892da2f4b09843b9c43f42a7f6881",
    "geometry_msgs/msg/Pose":  # [B]
        "RIHS01_d501954e9476cea2996984e812054b68026ae0bfae789d9a10b23daf35cc90fa",
    "geometry_msgs/msg/Quaternion":  # [B]
        "RIHS01_8a765f66778c8ff7c8ab94afcc590a2ed5325a1d9a076ffff38fbce36f458684",
    "geometry_msgs/msg/Vector3":  # [B]
        "RIHS01_cc12fe83e4c02719f1ce8070bfd14aecd40f75a96696a67a2a1f37f7dbb0765d",
    "sensor_msgs/msg/CompressedImage":  # [B]
        "RIHS01_15640771531571185e2efc8a100baf923961a4d15d5569652e6cb6691e8e371a",
    "std_msgs/msg/ColorRGBA":  # [B]
        "RIHS01_77a7a5b9ae477306097665106e0413ba74440245b1f3d0c6d6405fe5c7813fe8",
    "visualization_msgs/msg/MeshFile":  # [B]
        "RIHS01_7710ece15a148fb7c9b546364cfb215bb06098087bd6394fe5b73a493508f8c4",
    "visualization_msgs/msg/UVCoordinate":  # [B]
        "RIHS01_f27f7ed21fe360c6066944f856b801a0c0d1e94e815b6886444b42d90b196a26",
}


@pytest.mark.parametrize("type_name", sorted(PUBLISHED))
def test_hash_is_the_published_one(type_name):
    assert type_hash(type_name) == PUBLISHED[type_name]


def test_every_definition_is_cross_checked():
    assert set(PUBLISHED) == set(DEFINITIONS)


def test_hash_is_sha256_of_the_canonical_json():
    text = hashable_text(LASER_SCAN)
    assert text.startswith('{"type_description": {"type_name": "sensor_msgs/msg/LaserScan", '
                           '"fields": [{"name": "header", "type": {"type_id": 1, "capacity": 0, '
                           '"string_capacity": 0, "nested_type_name": "std_msgs/msg/Header"}}')
    assert '{"name": "ranges", "type": {"type_id": 154,' in text  # float32 (10) + unbounded seq (144)
    assert re.fullmatch(r"RIHS01_[0-9a-f]{64}", type_hash(LASER_SCAN))
    assert type_hash(LASER_SCAN)[7:] == hashlib.sha256(text.encode()).hexdigest()
    assert json.loads(text) == hashable_description(LASER_SCAN)


def test_referenced_types_sorted_by_name():
    refs = [t["type_name"] for t in hashable_description(MARKER_ARRAY)["referenced_type_descriptions"]]
    assert refs == sorted(refs) and len(refs) == 12 and "visualization_msgs/msg/Marker" in refs


def test_unknown_type_is_named():
    with pytest.raises(KeyError, match="no message definition for 'std_msgs/msg/String'"):
        type_hash("std_msgs/msg/String")
