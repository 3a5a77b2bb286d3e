"""A stand-in for a ROS 2 tool on an rmw_zenoh system, run as its own process by
tests/test_ros2_sink.py: ``python tests/ros2_probe.py ENDPOINT DOMAIN N``.

It opens its own Zenoh session (a client of ENDPOINT, loopback, no scouting), subscribes
to ``<domain>/**`` samples of LaserScan and MarkerArray as rmw_zenoh keys them, decodes
each payload with mcap-ros2-support's decoder (the official definitions) and each
attachment with ``zenoh.ext.z_deserialize`` (zenoh's own deserializer), until it has N of
each; then runs the liveliness query ``@ros2_lv/<domain>/**``. It prints one JSON line
(``{"tokens", "scan", "lines"}``), then waits (up to 60 s) for the node's token to be
deleted and prints ``{"left": token}``.
"""

from __future__ import annotations

import json
import sys
import threading

import zenoh
import zenoh.ext
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory

from service.ros2.messages import LASER_SCAN, MARKER_ARRAY, schema_text


def decoder(type_name: str):
    schema = Schema(id=1, name=type_name, encoding="ros2msg",
                    data=schema_text(type_name).encode())
    return DecoderFactory().decoder_for("cdr", schema)


def attachment(sample: zenoh.Sample) -> dict:
    seq, stamp, gid = zenoh.ext.z_deserialize(tuple[zenoh.ext.Int64, zenoh.ext.Int64, bytes],
                                              sample.attachment)
    return {"sequence": int(seq), "stamp_ns": int(stamp), "gid": bytes(gid).hex()}


def scan_summary(msg) -> dict:
    return {"frame_id": msg.header.frame_id, "sec": msg.header.stamp.sec,
            "nanosec": msg.header.stamp.nanosec, "angle_min": msg.angle_min,
            "angle_max": msg.angle_max, "angle_increment": msg.angle_increment,
            "n_ranges": len(msg.ranges), "range_max": msg.range_max}


def lines_summary(msg) -> dict:
    return {"markers": [{"id": m.id, "type": m.type, "action": m.action, "ns": m.ns,
                         "frame_id": m.header.frame_id,
                         "points": [[p.x, p.y, p.z] for p in m.points]} for m in msg.markers]}


def main(endpoint: str, domain: int, n: int) -> None:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    decode = {"scan": (decoder(LASER_SCAN), scan_summary),
              "lines": (decoder(MARKER_ARRAY), lines_summary)}
    got: dict[str, list] = {"scan": [], "lines": []}
    lock, enough, left = threading.Lock(), threading.Event(), threading.Event()
    left_token: list[str] = []

    def on_sample(name: str):
        dec, summary = decode[name]

        def on(sample: zenoh.Sample) -> None:
            item = {"key": str(sample.key_expr), **attachment(sample),
                    **summary(dec(sample.payload.to_bytes()))}
            with lock:
                if len(got[name]) < n:
                    got[name].append(item)
                if all(len(v) >= n for v in got.values()):
                    enough.set()
        return on

    def on_liveliness(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE and "/NN/" in str(sample.key_expr):
            left_token.append(str(sample.key_expr))
            left.set()

    with zenoh.open(conf) as session:
        # history: the tokens already there are announced too, so their DELETE comes as well
        watch = session.liveliness().declare_subscriber(f"@ros2_lv/{domain}/**", on_liveliness,
                                                        history=True)
        subs = [session.declare_subscriber(f"{domain}/**/sensor_msgs::msg::dds_::LaserScan_/*",
                                           on_sample("scan")),
                session.declare_subscriber(
                    f"{domain}/**/visualization_msgs::msg::dds_::MarkerArray_/*",
                    on_sample("lines"))]
        if not enough.wait(60):
            print(json.dumps({"error": f"timed out: {len(got['scan'])} scans, "
                              f"{len(got['lines'])} marker arrays"}), flush=True)
            return
        tokens = sorted(str(reply.ok.key_expr) for reply in
                        session.liveliness().get(f"@ros2_lv/{domain}/**", timeout=10) if reply.ok)
        with lock:
            print(json.dumps({"tokens": tokens, **got}), flush=True)
        left.wait(60)
        print(json.dumps({"left": left_token[0] if left_token else None}), flush=True)
        for sub in subs:
            sub.undeclare()
        watch.undeclare()


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))
