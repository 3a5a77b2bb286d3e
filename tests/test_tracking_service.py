"""Tracking in the service (issue 12): the pose sources, the payloads (track, pose, map),
the pipeline's hook, and replays and runs through real Zenoh sessions on loopback.

The sans-I/O parts (PoseBuffer, CarmenPoses, ScanTracker, the payload encoders, the option
checks) are driven directly; the rest runs ``scanlines replay`` / ``run`` in a subprocess
with a subscriber in this process.
"""

from __future__ import annotations

import json
import math
import threading

import numpy as np
import pytest
import zenoh

from mapping.carmen import read_carmen
from mapping.lineset import compose
from mapping.mapper import POSE_SOURCES
from service import payloads
from service.config import ConfigError, ServiceConfig, from_sources, load_toml
from service.tracking import CarmenPoses, PoseBuffer, ScanTracker, check_pose_options, sensor_pose
from service.zenoh_config import session_config
from tests._helpers import Collector, cli, daemon, free_port, wait_until
from tests.test_pipeline import ListSource

pytestmark = pytest.mark.timeout(120)


class StampedScan:
    def __init__(self, sequence: int, timestamp: float) -> None:
        self.sequence, self.timestamp = sequence, timestamp


def pose_json(stamp, x=0.0, y=0.0, theta=0.0) -> bytes:
    return json.dumps({"stamp": stamp, "x": x, "y": y, "theta": theta}).encode()


# ------------------------------------------------------------------ pose sources

def test_pose_buffer_hints_the_last_pose_at_or_before_the_scan_and_counts_the_bad_ones():
    buf = PoseBuffer("robot/odom", max_age=0.5)
    for t, x in ((10.0, 1.0), (10.2, 3.0), (10.1, 2.0)):  # one out of order
        buf.feed(pose_json(t, x))
    for bad in (b"not json", b"[1, 2]", pose_json(10.3, "x"), b'{"stamp": 1, "x": 0, "y": 0}',
                b'{"stamp": NaN, "x": 0, "y": 0, "theta": 0}', pose_json(10.3, True)):
        buf.feed(bad)
    assert buf(StampedScan(1, 10.15)) == ("odometry", 2.0, 0.0, 0.0)
    assert buf(StampedScan(2, 10.2)) == ("odometry", 3.0, 0.0, 0.0)  # at: included
    assert buf(StampedScan(3, 9.99)) is None  # every pose is newer
    assert buf(StampedScan(4, 10.71)) is None  # stale
    assert buf(StampedScan(5, math.nan)) is None
    assert buf.counters() == {"poses_received": 3, "poses_malformed": 6, "poses_missing": 3}


def test_carmen_poses_hand_each_scan_its_own_record_and_forget_older_ones():
    log = CarmenPoses("log")
    odom = CarmenPoses("odom")
    for seq in range(3):
        log.record(seq, (seq, 0.0, 0.1), (10.0 + seq, 0.0, 0.2) if seq else None)
        odom.record(seq, (seq, 0.0, 0.1), (10.0 + seq, 0.0, 0.2) if seq else None)
    assert log(StampedScan(1, 0.0)) == ("pose", 1.0, 0.0, 0.1)
    assert log(StampedScan(0, 0.0)) is None  # forgotten: older than one already taken
    assert odom(StampedScan(0, 0.0)) is None  # no ODOM before scan 0
    assert odom(StampedScan(2, 0.0)) == ("odometry", 12.0, 0.0, 0.2)
    with pytest.raises(ValueError, match="odom or log"):
        CarmenPoses("none")


def test_a_robot_pose_becomes_the_scan_frames_pose():
    """Robot x forward; the scan frame's y is forward: a point 1 m ahead of a robot at
    (1, 2) heading +y is at (1, 3), whichever frame it is written in."""
    robot = (1.0, 2.0, math.pi / 2)
    ahead_in_scan_frame = (0.0, 1.0, 0.0)
    np.testing.assert_allclose(compose(sensor_pose(robot), ahead_in_scan_frame)[:2], (1.0, 3.0),
                               atol=1e-12)
    ahead_in_robot_frame = (1.0, 0.0, 0.0)
    np.testing.assert_allclose(compose(robot, ahead_in_robot_frame)[:2], (1.0, 3.0), atol=1e-12)


def wall_lines(scan):
    from mapping import extract_lines

    return extract_lines(scan.ranges, scan.angles, method="iepf")


def test_scan_tracker_feeds_trusted_poses_and_odometry_in_the_scan_frame(shared_data):
    scans = list(read_carmen(shared_data / "intel-lab.clf.gz", limit=3))
    hints = iter([("pose", *s.pose) for s in scans])
    tracker = ScanTracker(pose_hint=lambda scan: next(hints))
    assert tracker.map_snapshot() is None
    for seq, s in enumerate(scans):
        step = tracker(StampedScanWithRanges(seq, s), wall_lines(s))
        assert step.pose.source == "log" and step.pose.sequence == seq
        np.testing.assert_allclose(step.pose.xytheta, sensor_pose(s.pose), atol=1e-12)
        assert len(step.track_ids) == len(wall_lines(s))
    stamp, sequence, lines = tracker.map_snapshot()
    assert (stamp, sequence) == (scans[-1].timestamp, 2) and lines

    odom = ScanTracker(pose_hint=lambda scan: ("odometry", *scans[scan.sequence].odometry))
    steps = [odom(StampedScanWithRanges(i, s), wall_lines(s)) for i, s in enumerate(scans)]
    assert steps[0].pose.source == "first"
    np.testing.assert_allclose(steps[0].pose.xytheta, sensor_pose(scans[0].odometry), atol=1e-12)
    assert {st.pose.source for st in steps[1:]} <= {"odom+lines", "odom"}


class StampedScanWithRanges(StampedScan):
    def __init__(self, sequence: int, carmen_scan) -> None:
        super().__init__(sequence, carmen_scan.timestamp)
        self.ranges, self.angles = carmen_scan.ranges, carmen_scan.angles


# ------------------------------------------------------------------ payloads

def test_lines_carry_their_track_and_pose_and_map_are_strict_json():
    from mapping.linemap import MapLine
    from mapping.mapper import Pose

    class Line:
        r, alpha, start, end, segments, n_points = 2.0, 0.5, (0.0, 1.0), (1.0, 1.0), None, 9
        covariance = np.eye(2)

    scan = StampedScan(7, 1.5)
    scan.ranges = np.zeros(3)
    msg = json.loads(payloads.encode_lines(scan, [Line(), Line()], sensor="s", method="wsac",
                                           track_ids=[4, 11]))
    assert [(ln["id"], ln["track"]) for ln in msg["lines"]] == [(0, 4), (1, 11)]
    assert "track" not in json.loads(payloads.encode_lines(scan, [Line()], sensor="s",
                                                           method="wsac"))["lines"][0]
    with pytest.raises(ValueError, match="1 track ids for 2 lines"):
        payloads.encode_lines(scan, [Line(), Line()], sensor="s", method="wsac", track_ids=[1])

    cov = np.diag([1.234567e-6, np.nan, 3e-8])
    pose = json.loads(payloads.encode_pose(Pose(1.5, 7, 1.0, -2.0, 0.25, cov, "odom+lines", True),
                                           sensor="s"))
    assert pose == {"schema": "scanlines/pose/v1", "sensor": "s", "sequence": 7, "stamp": 1.5,
                    "x": 1.0, "y": -2.0, "theta": 0.25, "source": "odom+lines", "degenerate": True,
                    "covariance": [[1.235e-06, 0.0, 0.0], [0.0, None, 0.0], [0.0, 0.0, 3e-08]]}

    lines = [MapLine(3, 2.0, 0.5, np.eye(2) * 2e-6, np.array([[[0.0, 1.0], [2.0, 1.0]],
                                                             [[3.0, 1.0], [4.0, 1.0]]]), 12, 1.25),
             MapLine(9, math.inf, -1.0, np.eye(2), np.zeros((0, 2, 2)), 1, math.nan)]
    m = json.loads(payloads.encode_map(1.5, 7, lines, sensor="s"))
    assert m["schema"] == "scanlines/map/v1" and (m["sequence"], m["stamp"]) == (7, 1.5)
    assert m["lines"][0] == {"track": 3, "r": 2.0, "alpha": 0.5, "hits": 12, "last_seen": 1.25,
                             "covariance": [[2e-06, 0.0], [0.0, 2e-06]],
                             "segments": [[[0.0, 1.0], [2.0, 1.0]], [[3.0, 1.0], [4.0, 1.0]]]}
    assert m["lines"][1]["r"] is None and m["lines"][1]["last_seen"] is None
    assert m["lines"][1]["segments"] == []
    assert json.loads(payloads.encode_map(0.0, 0, [], sensor="s"))["lines"] == []


# ------------------------------------------------------------------ options

@pytest.mark.parametrize(("values", "stream", "has_odometry", "needle"), [
    (dict(poses="odom"), "a live device", True, "--poses: odom: only a CARMEN log carries poses"),
    (dict(poses="log"), "a bare device capture", True, "this is a bare device capture"),
    (dict(poses="odom"), None, False, "--poses: odom: the log has no ODOM records"),
    (dict(poses="log", pose_key="robot/odom"), None, True, "two motion sources"),
    (dict(poses="log", tracking=False), None, True, "--poses: feeds tracking, which --no-tracking"),
    (dict(pose_key="robot/odom", tracking=False), "a live device", True, "--pose-key: feeds tracking"),
])
def test_pose_sources_that_cannot_work_are_refused(values, stream, has_odometry, needle):
    with pytest.raises(ConfigError, match=needle):
        check_pose_options(ServiceConfig(**values), stream, has_odometry)
    check_pose_options(ServiceConfig(poses="log"), None, False)  # the FLASER poses are always there
    check_pose_options(ServiceConfig(pose_key="robot/*/odom"), "a live device")


@pytest.mark.parametrize(("line", "needle"), [
    ('poses = "gps"', "--poses: invalid value 'gps'; accepted: none, odom, log"),
    ("map-rate = -1", "--map-rate: invalid value -1; accepted: a rate in Hz >= 0 (0 = only on query"),
    ("map_rate = inf", "--map-rate: invalid value inf"),
    ('map-rate = "5"', 'map-rate = "5" is a string; accepted: an integer or a float'),
    ('pose-key = "robot//odom"', "--pose-key: invalid value 'robot//odom'; accepted: a Zenoh key"),
    ('pose-key = "robot/odom?x=1"', "--pose-key: invalid value"),
    ("tracking = 1", "tracking = 1 is an integer; accepted: true or false"),
])
def test_config_file_keys_of_tracking_are_checked(tmp_path, line, needle):
    f = tmp_path / "t.toml"
    f.write_text(line + "\n")
    with pytest.raises(ConfigError, match=needle.replace("(", r"\(").replace("?", r"\?")):
        from_sources(None, load_toml(f))


def test_config_file_keys_of_tracking_load(tmp_path):
    f = tmp_path / "t.toml"
    f.write_text('tracking = false\nposes = "LOG"\npose-key = "robot/odom"\nmap_rate = 0\n')
    c = from_sources(None, load_toml(f))
    assert (c.tracking, c.poses, c.pose_key, c.map_rate) == (False, "log", "robot/odom", 0.0)
    assert ServiceConfig().tracking and ServiceConfig().map_rate == 1.0


@pytest.mark.timeout(60)
@pytest.mark.parametrize(("args", "needle"), [
    (("replay", "{data}/intel-lab.clf.gz", "--poses", "gps"),
     "--poses: invalid value 'gps'; accepted: none, odom, log"),
    (("replay", "{data}/lms200-real-38400.bin", "--poses", "odom"),
     "--poses: odom: only a CARMEN log carries poses, and this is a bare device capture"),
    (("replay", "{data}/laserazos-sm3.clf.gz", "--poses", "odom"),
     "--poses: odom: the log has no ODOM records (raw odometry); accepted for it: none, log"),
    (("run", "--poses", "log"), "--poses: log: only a CARMEN log carries poses, and this is a live device"),
    (("run", "--map-rate", "fast"), "--map-rate: invalid value 'fast'; accepted: a rate in Hz >= 0"),
    (("run", "--pose-key", "/robot/odom"), "--pose-key: invalid value '/robot/odom'; accepted: a Zenoh key"),
])
def test_cli_refuses_bad_tracking_options_in_one_line(shared_data, args, needle):
    proc = cli(*(a.format(data=shared_data) for a in args), "--rerun", "off")
    assert proc.returncode == 2, proc.stderr
    assert needle in proc.stderr and proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr


# ------------------------------------------------------------------ pipeline hook

class Keep:
    name = "keep"

    def __init__(self) -> None:
        self.stats = []

    def open(self) -> None: ...
    def close(self) -> None: ...
    def status(self, st) -> None: ...
    def event(self, ev) -> None: ...

    def publish(self, scan, lines, stats) -> None:
        self.stats.append((scan.sequence, stats.tracking))


def test_the_worker_tracks_each_scan_and_a_tracking_error_costs_only_that_scans_step():
    from service.pipeline import Pipeline

    seen = []

    class Step:
        def __init__(self, n: int) -> None:
            self.track_ids = list(range(n))

    def track(scan, lines):
        seen.append(scan.sequence)
        if scan.sequence == 2:
            raise RuntimeError("bad geometry")
        if scan.sequence == 4:
            return Step(1)  # one id for two lines: a step no sink could publish
        return ("step", scan.sequence, len(lines))

    keep = Keep()
    pipe = Pipeline(ListSource(5), [keep], extract=lambda scan: [1, 2], lossless=True, track=track)
    pipe.start()
    pipe.run(threading.Event(), status_interval=60)
    st = pipe.status(reset_window=False)
    pipe.stop()
    assert seen == [0, 1, 2, 3, 4]
    assert keep.stats == [(0, ("step", 0, 2)), (1, ("step", 1, 2)), (2, None), (3, ("step", 3, 2)),
                          (4, None)]
    assert st["tracking_errors"] == 2 and st["scans"] == 5 and st["tracking_p50_s"] > 0
    from service.pipeline import format_status

    assert "tracking p50 " in format_status(st) and "tracking errors 2" in format_status(st)
    untracked = Pipeline(ListSource(1), [], extract=lambda scan: [])
    assert "tracking_p50_s" not in untracked.status()


# ------------------------------------------------------------------ end to end

def world_points(scans) -> np.ndarray:
    """Every reading of ``scans`` (CarmenScan) in the world frame, each scan at its
    corrected (FLASER) pose."""
    out = []
    for s in scans:
        ok = np.isfinite(s.ranges)
        x, y, th = sensor_pose(s.pose)
        px, py = s.ranges[ok] * np.cos(s.angles[ok]), s.ranges[ok] * np.sin(s.angles[ok])
        c, sn = math.cos(th), math.sin(th)
        out.append(np.column_stack((x + c * px - sn * py, y + sn * px + c * py)))
    return np.concatenate(out)


def points_on(line: dict, pts: np.ndarray, tol: float = 0.03) -> int:
    """How many of ``pts`` lie within ``tol`` m of the map line and within its extent."""
    n = np.array([math.cos(line["alpha"]), math.sin(line["alpha"])])
    near = np.abs(pts @ n - line["r"]) < tol
    t = np.array([-n[1], n[0]])
    ends = np.array(line["segments"]).reshape(-1, 2) @ t
    along = pts @ t
    return int(np.sum(near & (along >= ends.min() - tol) & (along <= ends.max() + tol)))


@pytest.mark.slow
def test_replay_at_the_logs_poses_publishes_poses_tracks_and_a_world_frame_map(shared_data):
    limit = 40
    log = shared_data / "intel-lab.clf.gz"
    scans = list(read_carmen(log, limit=limit))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(session_config(listen=[endpoint])) as session:
        lines, poses = Collector(session, "scanlines/lms0/lines"), Collector(session, "scanlines/lms0/pose")
        maps = Collector(session, "scanlines/lms0/map")
        attachments = []
        session.declare_subscriber("scanlines/lms0/map", lambda sample: attachments.append(
            json.loads(sample.attachment.to_bytes())))
        with daemon(str(log), "--poses", "log", "--limit", str(limit), "--speed", "40",
                    "--map-rate", "5", "--rerun", "off", "--listen", f"tcp/127.0.0.1:{free_port()}",
                    "--connect", endpoint, command="replay") as proc:
            assert wait_until(lambda: len(poses.msgs) >= 5, 60), "".join(proc.output)
            replies = [r.ok for r in session.get("scanlines/lms0/map", timeout=10.0) if r.ok]
            pose_replies = [r.ok for r in session.get("scanlines/lms0/pose", timeout=10.0) if r.ok]
            assert proc.wait(60) == 0, "".join(proc.output)
    assert "tracking at its FLASER poses" in "".join(proc.output)
    # by query: the map as of the query, a pose of the latest scan
    assert len(replies) == 1 and str(replies[0].key_expr) == "scanlines/lms0/map"
    queried = json.loads(replies[0].payload.to_bytes())
    assert queried["schema"] == "scanlines/map/v1" and queried["lines"]
    assert len(pose_replies) == 1
    assert json.loads(pose_replies[0].payload.to_bytes())["schema"] == "scanlines/pose/v1"

    # one pose per scan the subscriber got (it may miss the first ones while the link comes up)
    seqs = [m["sequence"] for m in lines.msgs]
    assert seqs and seqs == list(range(limit - len(seqs), limit))
    by_seq = {m["sequence"]: m for m in poses.msgs}
    assert set(seqs) <= set(by_seq)
    for seq in seqs:
        p = by_seq[seq]
        assert p["source"] == "log" and p["stamp"] == lines.msgs[seqs.index(seq)]["stamp"]
        np.testing.assert_allclose([p["x"], p["y"], p["theta"]], sensor_pose(scans[seq].pose),
                                   atol=1e-5)
        assert np.shape(p["covariance"]) == (3, 3)
    assert all("track" in ln for m in lines.msgs for ln in m["lines"])
    assert len({ln["track"] for m in lines.msgs for ln in m["lines"]}) < sum(
        len(m["lines"]) for m in lines.msgs)  # some wall keeps its track

    # published at its rate and once more at the end; in the world frame: each map line with
    # a few hits lies on the log's readings placed at the corrected poses
    assert maps.msgs and maps.msgs[-1]["sequence"] == limit - 1
    assert attachments[-1] == {"sequence": limit - 1, "stamp": maps.msgs[-1]["stamp"]}
    final = maps.msgs[-1]["lines"]
    pts = world_points(scans)
    seen = [ln for ln in final if ln["hits"] >= 3]
    assert seen
    on = [points_on(ln, pts) for ln in seen]
    # >= 5 readings per hit within 3 cm (at the robot's pose, not the scan frame's, 1 in 4 would)
    assert sum(k >= 5 * ln["hits"] for k, ln in zip(on, seen, strict=True)) >= 0.8 * len(seen), on
    assert all(ln["track"] in {t for m in lines.msgs for t in (x["track"] for x in m["lines"])}
               for ln in seen)


@pytest.mark.slow
def test_replay_with_odom_records_uses_them_as_the_prior(shared_data):
    limit = 15
    log = shared_data / "intel-lab.clf.gz"
    scans = list(read_carmen(log, limit=limit))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(session_config(listen=[endpoint])) as session:
        poses = Collector(session, "scanlines/lms0/pose")
        lines = Collector(session, "scanlines/lms0/lines")
        proc = cli("replay", str(log), "--poses", "odom", "--limit", str(limit), "--speed", "20",
                   "--rerun", "off", "--listen", f"tcp/127.0.0.1:{free_port()}", "--connect", endpoint)
        assert proc.returncode == 0, proc.stderr
        assert wait_until(lambda: len(poses.msgs) >= len(lines.msgs) > 0, 10)
    by_seq = {m["sequence"]: m for m in poses.msgs}
    assert {m["sequence"] for m in lines.msgs} <= set(by_seq)
    assert all(by_seq[s]["source"] in ("odom+lines", "odom") for s in by_seq if s > 0)
    assert any(m["source"] == "odom+lines" for m in poses.msgs)
    if 0 in by_seq:  # the world frame is the odometry's: the first pose is the first reading
        p = by_seq[0]
        assert p["source"] == "first"
        np.testing.assert_allclose([p["x"], p["y"], p["theta"]], sensor_pose(scans[0].odometry),
                                   atol=1e-5)


@pytest.mark.slow
def test_no_tracking_is_the_stream_as_before(shared_data):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(session_config(listen=[endpoint])) as session:
        lines = Collector(session, "scanlines/lms0/lines")
        poses, maps = Collector(session, "scanlines/lms0/pose"), Collector(session, "scanlines/lms0/map")
        proc = cli("replay", str(shared_data / "intel-lab.clf.gz"), "--no-tracking", "--limit",
                   "10", "--speed", "20", "--rerun", "off", "--listen",
                   f"tcp/127.0.0.1:{free_port()}", "--connect", endpoint)
        assert proc.returncode == 0, proc.stderr
    assert lines.msgs and all("track" not in ln for m in lines.msgs for ln in m["lines"])
    assert poses.msgs == [] and maps.msgs == []
    assert "tracking" not in proc.stdout


@pytest.mark.slow
def test_run_with_a_pose_key_takes_odometry_from_a_zenoh_publisher():
    """A publisher in this test answers every lines message with an odometry pose at that
    scan's stamp (so the next scan has a fresh one) after three malformed samples."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(session_config(listen=[endpoint])) as session:
        pub = session.declare_publisher("robot/odom", encoding=zenoh.Encoding.APPLICATION_JSON)
        poses = Collector(session, "scanlines/lms0/pose")
        status = Collector(session, "scanlines/lms0/status")
        malformed_sent = threading.Event()

        def on_lines(sample) -> None:
            if not malformed_sent.is_set():
                for bad in (b"{", b'{"stamp": 1}', b'{"stamp": 1, "x": "a", "y": 0, "theta": 0}'):
                    pub.put(bad)
                malformed_sent.set()
            stamp = json.loads(sample.payload.to_bytes())["stamp"]
            pub.put(pose_json(stamp, 0.0, 0.0, 0.0))

        session.declare_subscriber("scanlines/lms0/lines", on_lines)
        with daemon("--pose-key", "robot/odom", "--rerun", "off", "--status-interval", "0.5",
                    "--listen", f"tcp/127.0.0.1:{free_port()}", "--connect", endpoint) as proc:
            assert wait_until(lambda: poses.count(source="odom+lines") >= 5, 60), "".join(proc.output)
            assert wait_until(lambda: any(m.get("poses_malformed") == 3 and m["poses_received"] > 0
                                          for m in status.msgs), 30), status.msgs[-1:]
            assert "odometry from robot/odom" in "".join(proc.output)
            proc.terminate()
            assert proc.wait(30) == 0, "".join(proc.output)
    # every pose names a source the schema knows (a scan no line registered: "velocity")
    assert {m["source"] for m in poses.msgs} <= set(POSE_SOURCES) - {"log"}


def test_the_rerun_sink_gets_the_map_only_when_its_constructor_takes_it():
    from service.app import rerun_map_options

    class Old:
        def __init__(self, mode, *, sensor="lms0") -> None: ...

    class New:
        def __init__(self, mode, *, map_lines=None, map_interval=1.0) -> None: ...

    tracker = ScanTracker(pose_hint=None)
    assert rerun_map_options(Old, tracker, 5.0) == {}
    assert rerun_map_options(New, None, 5.0) == {}
    assert rerun_map_options(New, tracker, 4.0) == {"map_lines": tracker.map_lines, "map_interval": 0.25}
    assert rerun_map_options(New, tracker, 0.0)["map_interval"] == 1.0


def _rerun_takes_the_map() -> bool:
    import inspect

    from service.sinks.rerun_sink import RerunSink

    return "map_lines" in inspect.signature(RerunSink.__init__).parameters


@pytest.mark.slow
@pytest.mark.skipif(not _rerun_takes_the_map(), reason="RerunSink without map_lines (issue 12's world/)")
def test_replay_draws_the_line_map_in_rerun(shared_data, tmp_path):
    from rerun.chunk import RrdReader

    rrd = tmp_path / "world.rrd"
    proc = cli("replay", str(shared_data / "intel-lab.clf.gz"), "--poses", "log", "--limit", "10",
               "--speed", "max", "--map-rate", "0", "--rerun", f"save:{rrd}",
               "--listen", f"tcp/127.0.0.1:{free_port()}")
    assert proc.returncode == 0, proc.stderr
    rows: dict[str, int] = {}
    for chunk in RrdReader(str(rrd)).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    assert rows.get("/world/map", 0) >= 1, rows  # --map-rate 0: Rerun's map still every 1 s


def test_the_warm_up_loads_trackings_kernels_where_mapping_has_them(monkeypatch):
    import mapping.linemap
    import mapping.registration
    from service.warmup import load_tracking_kernels

    called = []
    monkeypatch.setattr(mapping.linemap, "compile_kernels", lambda: called.append("map"), raising=False)
    monkeypatch.setattr(mapping.registration, "load_compiled", lambda: called.append("reg"), raising=False)
    load_tracking_kernels()
    assert called == ["map", "reg"]
    monkeypatch.delattr(mapping.linemap, "compile_kernels")
    monkeypatch.delattr(mapping.registration, "load_compiled")
    load_tracking_kernels()  # a mapping without them: nothing to load
    assert called == ["map", "reg"]
