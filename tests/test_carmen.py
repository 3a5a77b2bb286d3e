"""The CARMEN reader on the real logs, and every method on real scans."""

from __future__ import annotations

import gzip
import math

import numpy as np
import pytest

from mapping import extract_lines
from mapping.carmen import CarmenStats, beam_angles, no_return_mask, parse_flaser, read_carmen
from service.benchmark.synthetic import line_residuals

LOGS = {  # name: (scans, beams, no-return codes in metres present in the raw file, no-returns)
    "intel-lab.clf.gz": (910, 180, (81.83,), 4172),
    "fr079.clf.gz": (4791, 360, (81.91,), 36004),
    "laserazos-sm3.clf.gz": (778, 361, (8.183, 8.191, 8.187), 17768),
}


def raw_ranges(path):
    with gzip.open(path, "rt") as fh:
        for text in fh:
            if text.startswith("FLASER"):
                f = text.split()
                n = int(f[1])
                yield np.array(f[2:2 + n], dtype=float)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("name", sorted(LOGS))
def test_log_scan_counts_angles_and_no_returns(shared_data, name):
    n_scans, n_beams, codes, no_returns = LOGS[name]
    stats = CarmenStats()
    scans = list(read_carmen(shared_data / name, stats))
    assert stats.scans == len(scans) == n_scans
    assert stats.skipped == 0
    assert all(s.ranges.shape == (n_beams,) and s.angles.shape == (n_beams,) for s in scans)
    angles = scans[0].angles
    assert angles[0] == pytest.approx(0.0)  # -90 deg (the robot's right) = scan-frame 0
    step = math.pi / (n_beams - (n_beams % 2))  # 180 beams: 1 deg, 360/361: 0.5 deg
    assert np.allclose(np.diff(angles), step)
    # Every no-return code of the raw file became NaN, and nothing else did.
    raw = np.concatenate(list(raw_ranges(shared_data / name)))
    ours = np.concatenate([s.ranges for s in scans])
    for code in codes:
        hits = np.isclose(raw, code, atol=5e-5)
        assert hits.any(), code
        assert np.all(np.isnan(ours[hits]))
    assert np.isnan(ours).sum() == stats.no_return == no_return_mask(raw).sum() == no_returns
    # Exactly the readings in the code band are no-returns: the cm logs' real 8.18 / 8.19 m
    # readings (mm-mode codes 0x1FFA / 0x1FFE) stay ranges.
    band = raw >= min(codes) - 5e-5
    assert np.array_equal(np.isnan(ours), band)
    if name != "laserazos-sm3.clf.gz":
        assert np.any(np.isclose(ours, 8.19, atol=1e-9))
    finite = np.isfinite(ours)
    assert np.array_equal(ours[finite], raw[finite])
    assert np.nanmax(ours) < 80.0
    assert all(np.isfinite(s.timestamp) for s in scans)
    assert scans[-1].timestamp > scans[0].timestamp


def flaser(ranges, t=123.25, pose="1 2 0.5") -> str:
    """A FLASER line with these range texts."""
    return f"FLASER {len(ranges)} {' '.join(map(str, ranges))} {pose} 1 2 0.5 {t} host {t}"


def test_parse_flaser_and_malformed_lines(tmp_path):
    good = flaser(["1.5"] * 179 + ["8.187"])
    scan = parse_flaser(good)
    assert scan.pose == (1.0, 2.0, 0.5)
    assert scan.timestamp == 123.25
    assert np.isnan(scan.ranges[-1]) and np.all(scan.ranges[:-1] == 1.5)  # mm mode: 0x1FFB
    assert parse_flaser("ODOM 0 0 0 0 0 0 1 host 1") is None
    bad = {  # reason: line
        "wrong field count": "FLASER 180 1 2 3",
        "no beam count": "FLASER x",
        "non-numeric": good.replace("1.5", "abc", 1),
        "negative range": flaser(["-1"] * 180),
        "NaN or infinite": flaser(["nan"] + ["1.5"] * 179),
    }
    log = tmp_path / "log.clf"
    log.write_text("\n".join(["# comment", good, *bad.values(), flaser(["1.5"] * 179 + ["inf"]),
                               flaser(["1.5"] * 180, t="nan"), flaser(["1.5"] * 180, pose="1 inf 0"),
                               flaser(["1.5"] * 180, t="1e18"), flaser(["1.5"] * 180, t="-5"),
                               flaser(["1.5"] * 181).replace("FLASER 181", "FLASER 180"),
                               flaser(["1.5"] * 179 + ["1e300"]), good]) + "\n")
    stats = CarmenStats()
    assert len(list(read_carmen(log, stats))) == 2
    assert (stats.scans, stats.skipped, stats.no_return) == (2, 12, 2)
    assert stats.skipped_by_reason == {"wrong field count": 2, "no beam count": 1, "non-numeric": 1,
                                       "negative range": 1, "NaN or infinite": 4, "bad timestamp": 2,
                                       "range over 1000 m": 1}
    assert len(list(read_carmen(log, limit=1))) == 1
    # gzip or not by its content, not its name
    (tmp_path / "log.clf.gz").write_bytes(log.read_bytes())
    (tmp_path / "packed.clf").write_bytes(gzip.compress(log.read_bytes()))
    assert [len(list(read_carmen(tmp_path / name))) for name in ("log.clf.gz", "packed.clf")] == [2, 2]


def write_log(path, scans, params=()):
    path.write_text("".join(f"PARAM {k} {v} host 0\n" for k, v in params)
                    + "".join(flaser(r, t=i) + "\n" for i, r in enumerate(scans)))
    return path


def read_ranges(path):
    stats = CarmenStats()
    return np.array([s.ranges for s in read_carmen(path, stats)]), stats


def test_cm_log_keeps_real_8_19_m_readings_and_drops_its_cm_codes(tmp_path):
    # Two decimals throughout: cm units, where 8.19 m is a distance and 81.83 / 81.91 codes.
    scans = [["8.19", "8.18", "8.183", "81.83", "2.5"][:2] + ["81.83", "81.91", "2.5"]] * 3
    ranges, stats = read_ranges(write_log(tmp_path / "cm.clf", [r * 36 for r in scans]))
    assert stats.rules.resolution == pytest.approx(0.01)
    assert np.all(ranges[:, 0::5] == 8.19) and np.all(ranges[:, 1::5] == 8.18)
    assert np.isnan(ranges[:, 2::5]).all() and np.isnan(ranges[:, 3::5]).all()
    assert stats.no_return == 2 * 36 * 3


def test_mm_log_codes_follow_its_measuring_mode(tmp_path):
    # Up to 8.191 m in mm: the 8 m mode, 8.183 .. 8.191 are codes.
    mm8 = [["3.727", "8.183", "8.191", "8.187", "1.2"] * 36]
    ranges, _ = read_ranges(write_log(tmp_path / "mm8.clf", mm8))
    assert np.isnan(ranges[0, 1::5]).all() and np.isnan(ranges[0, 2::5]).all()
    # Values beyond 8.191 m in mm: a 16 m mode, where 8.183 m is a distance and 16.383 a code.
    mm16 = [["9.215", "8.183", "8.191", "16.383", "16.375"] * 36]
    ranges, stats = read_ranges(write_log(tmp_path / "mm16.clf", mm16))
    assert np.all(ranges[0, 0::5] == 9.215) and np.all(ranges[0, 1::5] == 8.183)
    assert np.all(ranges[0, 2::5] == 8.191)
    assert np.isnan(ranges[0, 3::5]).all() and np.isnan(ranges[0, 4::5]).all()
    assert stats.no_return == 72
    # 32 m mode (Radish logs' 32.767 m = 0x7FFF): 16.383 is a distance there.
    mm32 = [["20.5", "16.383", "32.767", "32.759", "1.0"] * 36]
    ranges, _ = read_ranges(write_log(tmp_path / "mm32.clf", mm32))
    assert np.all(ranges[0, 1::5] == 16.383)
    assert np.isnan(ranges[0, 2::5]).all() and np.isnan(ranges[0, 3::5]).all()


def test_log_maximum_range_marks_no_return_and_finer_values_get_no_code_table(tmp_path):
    # A Radish-style log: "no return" at or just above robot_front_laser_max (50 m).
    values = ["50.0", "51.3", "50.73", "49.99", "8.19"] * 36
    ranges, stats = read_ranges(write_log(tmp_path / "max.clf", [values],
                                          params=[("robot_front_laser_max", "50")]))
    assert stats.rules.max_range == 50.0
    assert np.isnan(ranges[0, 0::5]).all() and np.isnan(ranges[0, 1::5]).all()
    assert np.isnan(ranges[0, 2::5]).all()
    assert np.all(ranges[0, 3::5] == 49.99) and np.all(ranges[0, 4::5] == 8.19)
    # Without the PARAM line the same values are real ranges (cm, beyond 81.91: no LMS table).
    ranges, _ = read_ranges(write_log(tmp_path / "nomax.clf", [["50.0", "90.5", "8.19"] * 60]))
    assert np.isfinite(ranges).all()
    # Finer than a millimetre (a simulator): no LMS unit, no code table.
    ranges, stats = read_ranges(write_log(tmp_path / "fine.clf", [["8.1830", "8.1911", "1.23456"] * 60]))
    assert stats.rules.resolution == 0.0 and np.isfinite(ranges).all()


def test_beam_angles_rejects_unknown_layouts():
    assert np.degrees(beam_angles(361)[[0, -1]]) == pytest.approx([0.0, 180.0])
    assert np.degrees(beam_angles(180)[[0, -1]]) == pytest.approx([0.0, 179.0])
    with pytest.raises(ValueError, match="200-beam"):
        beam_angles(200)  # fits no LMS variant over 180 deg


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", sorted(LOGS))
def test_every_method_runs_on_real_scans_with_sane_residuals(shared_data, name):
    every = {"intel-lab.clf.gz": 23, "fr079.clf.gz": 120, "laserazos-sm3.clf.gz": 20}[name]
    scans = list(read_carmen(shared_data / name))[::every]
    assert len(scans) >= 35
    for method in ("wsac", "smsm", "iepf"):
        sq, count, lines_total = 0.0, 0, 0
        for i, scan in enumerate(scans):
            lines = extract_lines(scan.ranges, scan.angles, method=method, seed=i)
            lines_total += len(lines)
            for line in lines:
                e = line_residuals(line, scan.ranges, scan.angles)
                assert np.all(np.isfinite(e)) and np.all(np.isfinite(scan.ranges[line.indices]))
                # Loose per line (a real scan has corners, glass, clutter); tight in aggregate.
                assert np.max(np.abs(e)) < 0.5 and math.sqrt(e @ e / e.size) < 0.1, (method, scan.line, line)
                sq += float(e @ e)
                count += e.size
        rms = math.sqrt(sq / count)
        assert rms < 0.04, (method, rms)
        assert lines_total >= 2 * len(scans), (method, lines_total)


def test_each_scan_carries_the_last_odom_record_before_it(tmp_path):
    from mapping.carmen import parse_odom, read_carmen

    ranges = " ".join(["1.0"] * 180)
    text = "\n".join([
        "ODOM 0.5 0.25 0.1 0 0 0 1.0 host 1.0",
        "ODOM 0.75 0.25 0.2 0 0 0 1.5 host 1.5",
        f"FLASER 180 {ranges} 9 9 9 9 9 9 1.6 host 1.6",
        f"FLASER 180 {ranges} 9 9 9 9 9 9 1.7 host 1.7",
        "ODOM x 0 0 0 0 0 1.8 host 1.8",
        "ODOM 1.0 0.5 nan 0 0 0 1.8 host 1.8",
        "ODOM 1.0 0.5 0.3 0 0 0 1.9 host 1.9",
        f"FLASER 180 {ranges} 9 9 9 9 9 9 2.0 host 2.0",
    ]) + "\n"
    path = tmp_path / "odom.clf"
    path.write_text(f"FLASER 180 {ranges} 9 9 9 9 9 9 0.5 host 0.5\n" + text)
    scans = list(read_carmen(path))
    assert [s.odometry for s in scans] == [None, (0.75, 0.25, 0.2), (0.75, 0.25, 0.2), (1.0, 0.5, 0.3)]
    assert scans[1].pose == (9.0, 9.0, 9.0)
    assert parse_odom("ODOM 1 2") is None and parse_odom("FLASER 1") is None
