"""The CARMEN reader on the real logs, and every method on real scans."""

from __future__ import annotations

import gzip
import math

import numpy as np
import pytest

from mapping import extract_lines
from mapping.bench import line_residuals
from mapping.carmen import CarmenStats, beam_angles, no_return_mask, parse_flaser, read_carmen

LOGS = {  # name: (scans, beams, no-return codes in metres present in the raw file)
    "intel-lab.clf.gz": (910, 180, (81.83,)),
    "fr079.clf.gz": (4791, 360, (81.91,)),
    "laserazos-sm3.clf.gz": (778, 361, (8.183, 8.191, 8.187)),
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
    n_scans, n_beams, codes = LOGS[name]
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
    assert np.isnan(ours).sum() == stats.no_return == no_return_mask(raw).sum()
    finite = np.isfinite(ours)
    assert np.array_equal(ours[finite], raw[finite])
    assert np.nanmax(ours) < 80.0
    assert all(np.isfinite(s.timestamp) for s in scans)
    assert scans[-1].timestamp > scans[0].timestamp


def test_parse_flaser_and_malformed_lines(tmp_path):
    values = " ".join(["1.5"] * 178 + ["81.83", "8.187"])
    good = f"FLASER 180 {values} 1 2 0.5 1 2 0.5 123.25 host 123.5"
    scan = parse_flaser(good)
    assert scan.pose == (1.0, 2.0, 0.5)
    assert scan.timestamp == 123.25
    assert np.isnan(scan.ranges[-2:]).all() and np.all(scan.ranges[:-2] == 1.5)
    assert parse_flaser("ODOM 0 0 0 0 0 0 1 host 1") is None
    log = tmp_path / "log.clf"
    log.write_text("\n".join([
        "# comment", good, "FLASER 180 1 2 3", "FLASER x", good.replace("1.5", "abc", 1),
        "FLASER 180 " + " ".join(["-1"] * 180) + " 1 2 0.5 1 2 0.5 1 h 1", good,
    ]) + "\n")
    stats = CarmenStats()
    assert len(list(read_carmen(log, stats))) == 2
    assert (stats.scans, stats.skipped, stats.no_return) == (2, 4, 4)
    assert len(list(read_carmen(log, limit=1))) == 1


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
