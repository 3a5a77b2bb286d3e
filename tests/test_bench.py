"""The benchmark engine: matching, tallies, a small run against the quality bars, the CLI."""

from __future__ import annotations

import gzip
import math

import numpy as np
import pytest

from mapping.carmen import RangeRules
from mapping.line import Line, Segment
from service.benchmark.real_logs import (
    FAR_DR,
    PLETally,
    RealLog,
    RealScan,
    carmen_max_range,
    ray_errors,
    run_real_logs,
    sample_indices,
    valid_rays,
)
from service.benchmark.report import condition_line, format_bars, format_report
from service.benchmark.sweep import parse_sweep, sweep_example
from service.benchmark.synthetic import (
    MIN_SAMPLES,
    TOO_FEW,
    BenchConfig,
    BenchScan,
    MatchGate,
    check_bars,
    match_lines,
    run_benchmark,
    sensor_params,
    simulate,
    verdict,
    wall_crb,
)
from service.cli import main
from tests._helpers import cli, line_of_beams, two_wall_scan

_line = line_of_beams


def _two_wall_scan():
    # two_wall_scan's walls; beam 30 spurious.
    ranges, angles, wall_ids = two_wall_scan()
    spurious = np.zeros(100, dtype=bool)
    spurious[30] = True
    ranges = ranges.copy()
    ranges[30] = 9.0
    truth = {1: (2.0, math.pi / 2), 2: (3.0, math.pi)}
    scan = BenchScan(np.zeros(3), ranges, np.abs(ranges), wall_ids, spurious, truth)
    return scan, angles


def test_match_lines_best_fragments_and_false():
    scan, angles = _two_wall_scan()
    lines = [
        _line(scan.ranges, angles, range(0, 20)),     # wall 1, fragment (fewer clean readings)
        _line(scan.ranges, angles, [i for i in range(20, 60) if i != 30]),  # wall 1, its line
        _line(scan.ranges, angles, range(60, 100)),   # wall 2
        _line(scan.ranges, angles, range(55, 65)),    # across the corner: matches no wall
    ]
    m = match_lines(lines, scan)
    assert m.best == {1: 1, 2: 2}
    assert m.fragments == {1: [0], 2: []}
    assert m.false == [3]


def test_match_gate_rejects_a_line_with_wrong_parameters():
    scan, angles = _two_wall_scan()
    ranges = scan.ranges.copy()
    ranges[:20] *= 1.2  # readings aimed at wall 1, but the line is 0.4 m off
    shifted = BenchScan(scan.pose, ranges, scan.true_ranges, scan.wall_ids, scan.spurious, scan.truth)
    line = _line(ranges, angles, range(0, 20))
    assert match_lines([line], shifted).false == [0]
    assert match_lines([line], shifted, MatchGate(max_dr=1.0, max_dalpha=0.5)).best == {1: 0}


def test_match_gate_widens_with_the_walls_cramer_rao_uncertainty():
    gate = MatchGate()
    assert gate.admits(0.29, 0.09) and not gate.admits(0.0, 0.15)  # the fixed box, no CRB
    sliver = np.diag([0.01**2, 0.09**2])  # 15 readings over 0.3 m at sigma 3 cm: alpha std ~0.09 rad
    assert gate.admits(0.0, 0.2, sliver)  # 2.2 CRB std: an efficient fit may land there
    assert not gate.admits(0.0, 0.4, sliver)  # 4.4 std: chi-square 2 dof beyond 99.9 %
    assert not gate.admits(0.35, 0.0, sliver)  # outside the box, and r is well determined (35 std)
    assert not gate.admits(0.0, 0.6, np.diag([1.0, 1.0]))  # the hard cap holds whatever the CRB
    assert not gate.admits(0.0, 0.15, np.full((2, 2), np.nan))  # no CRB: the fixed box only
    assert not MatchGate(chi2=0).admits(0.0, 0.2, sliver)
    tight = np.diag([0.005**2, 0.002**2])  # a long wall: the box is the floor, never narrower
    assert gate.admits(0.2, 0.08, tight)


def test_match_gate_admits_a_line_that_agrees_with_the_scans_own_evidence():
    scan, angles = _two_wall_scan()
    ranges = scan.ranges.copy()
    ranges[:20] *= 1.2  # the line is 0.4 m off the true wall 1 ...
    line = _line(ranges, angles, range(0, 20))
    crb = {1: np.diag([0.01**2, 0.01**2])}
    shifted = BenchScan(scan.pose, ranges, scan.true_ranges, scan.wall_ids, scan.spurious, scan.truth, crb)
    assert match_lines([line], shifted).false == [0]
    # ... but the wall's own clean readings in this scan say the same: it is the wall's line
    with_evidence = BenchScan(scan.pose, ranges, scan.true_ranges, scan.wall_ids, scan.spurious, scan.truth, crb,
                              {1: (line.r, line.alpha)})
    assert match_lines([line], with_evidence).best == {1: 0}
    moved = BenchScan(scan.pose, ranges, scan.true_ranges, scan.wall_ids, scan.spurious, scan.truth, crb,
                      {1: (line.r + 0.5, line.alpha)})
    assert match_lines([line], moved).false == [0]


def test_simulated_scans_carry_crb_and_evidence():
    scan = simulate(BenchConfig(scans=3, seed=1))[1]
    for w in scan.truth:
        on = (~scan.spurious) & np.isfinite(scan.ranges) & (scan.wall_ids == w)
        if np.count_nonzero(on) >= 15:
            r, a = scan.evidence[w]
            assert abs(r - scan.truth[w][0]) < 0.1 and np.all(np.isfinite(scan.crb[w]))


def test_wall_crb_scales_with_sigma_and_readings():
    angles = np.linspace(1.0, 2.0, 60)
    true = 2.0 / np.sin(angles)
    r1, a1 = wall_crb(true, angles, 0.03)
    r2, a2 = wall_crb(true, angles, 0.06)
    assert r2 == pytest.approx(2 * r1) and a2 == pytest.approx(2 * a1)
    r4, _ = wall_crb(true[::4], angles[::4], 0.03)
    assert r4 == pytest.approx(2 * r1, rel=0.1)  # a quarter of the readings: twice the std
    assert all(math.isnan(v) for v in wall_crb(true[:2], angles[:2], 0.03))


def test_simulation_is_deterministic_and_matches_the_paper_setup():
    cfg = BenchConfig(scans=5, seed=3)
    a, b = simulate(cfg), simulate(cfg)
    assert len(a) == 5 and a[0].ranges.shape == (361,)
    assert all(np.array_equal(x.ranges, y.ranges, equal_nan=True) for x, y in zip(a, b, strict=True))
    frac = np.mean(np.concatenate([s.spurious for s in simulate(BenchConfig(scans=40))]))
    assert frac == pytest.approx(0.2, abs=0.02)


def test_sensor_params_scale_noise_tied_lengths_only():
    smsm = sensor_params("smsm", 0.06)
    assert smsm.split_distance == pytest.approx(0.24)
    assert smsm.breakpoints.sigma_r == pytest.approx(0.06)
    assert smsm.min_length == pytest.approx(0.3)
    assert sensor_params("wsac", 0.01).sigma == pytest.approx(0.01)
    assert sensor_params("iepf", 0.03) == sensor_params("iepf", 0.03)


def test_parse_sweep_names_what_is_accepted():
    assert parse_sweep("smsm.split_distance=0.1,0.12") == ("smsm", "split_distance", [0.1, 0.12])
    assert parse_sweep("smsm.min_points=3,4") == ("smsm", "min_points", [3, 4])
    assert parse_sweep("smsm.breakpoints.lambda_angle=0.1")[1] == "breakpoints.lambda_angle"
    with pytest.raises(ValueError, match="accepted: wsac, smsm, iepf"):
        parse_sweep("ransac.t=1")
    with pytest.raises(ValueError, match="fields here: .*split_distance"):
        parse_sweep("iepf.nope=1")
    with pytest.raises(ValueError, match="cannot read 'x' as int"):
        parse_sweep("smsm.min_points=x")
    with pytest.raises(ValueError, match="METHOD.FIELD=V1,V2"):
        parse_sweep("smsm")


@pytest.fixture(scope="module")
def small_run():
    return run_benchmark(BenchConfig(scans=100, seed=0), {"wsac": None, "smsm": None}, progress=False)


@pytest.mark.timeout(120)
def test_small_benchmark_wsac_quality(small_run):
    # Looser than the bars (measured at 1000 scans), tight enough to catch a regression.
    # Per-wall minima are noisy at 100 scans (wall 10 has ~9 eligible scans), so the tight
    # assertions are on readings and scans pooled over walls.
    res = small_run.methods["wsac"]
    o = res.overall()
    assert sorted(res.walls) == list(range(1, 13))
    assert o["max_dr_over_crb"] <= 2.5
    assert o["max_dalpha_over_crb"] <= 2.5
    assert o["min_clean_pct"] >= 85.0
    assert o["min_detection_pct"] >= 80.0
    assert o["max_lines_per_detection"] <= 1.25
    assert o["false_per_scan"] <= 0.05
    walls = res.walls.values()
    assert sum(t.clean_on_best for t in walls) >= 0.98 * sum(t.clean for t in walls)
    assert sum(t.detected for t in walls) >= 0.99 * sum(t.eligible for t in walls)
    assert sum(t.lines_when_detected for t in walls) <= 1.05 * sum(t.detected for t in walls)
    mean_ratio = np.mean([t.summary()["dr_over_crb"] for t in walls])
    assert mean_ratio <= 1.3


@pytest.mark.timeout(120)
def test_small_benchmark_smsm_is_a_strong_baseline(small_run):
    o = small_run.methods["smsm"].overall()
    assert o["max_dr_over_crb"] <= 2.0
    assert o["min_clean_pct"] >= 80.0
    assert o["false_per_scan"] <= 0.2
    walls = small_run.methods["smsm"].walls.values()
    assert sum(t.clean_on_best for t in walls) >= 0.88 * sum(t.clean for t in walls)
    # WSAC associates more of the readings aimed at a wall, summed over walls.
    w = small_run.methods["wsac"].walls.values()
    s = small_run.methods["smsm"].walls.values()
    assert sum(t.aimed_on_lines for t in w) > sum(t.aimed_on_lines for t in s)


def test_report_and_bars_cover_every_wall(small_run):
    text = format_report(small_run)
    for heading in ("## WSAC (Table 1)", "## SMSM (Table 1)", "## Time per scan", "## WSAC against SMSM",
                    "## Pass/fail against WSAC's quality bars"):
        assert heading in text
    table = text.split("## WSAC (Table 1)")[1].split("## SMSM")[0]
    assert sum(line.startswith("| ") and line[2:4].strip().isdigit() for line in table.splitlines()) == 12
    bars = check_bars(small_run)
    assert len(bars) == 11 and all(ok in (True, False, TOO_FEW) for _, _, ok in bars)
    assert "FAIL" not in format_bars([("numpy backend time per scan (information, not a bar)", "6 ms", None)])


@pytest.mark.timeout(180)
def test_cli_writes_markdown_and_png(tmp_path, capsys):
    out = tmp_path / "tmp"
    assert main(["bench", "--scans", "20", "--out", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert (out / "bench.md").read_text().strip() in text
    assert "## Other conditions" in text and "sigma 5 cm, 20 scans" in text and "spurious 40 %" in text
    if "## WSAC-NUMPY" in text:  # WSAC ran compiled: its numpy path was timed beside it, same lines
        assert "Same lines, matches and errors as WSAC on every scan: yes" in text
        assert "| WSAC-NUMPY |" in text.split("## Time per scan")[1]
    png = (out / "bench.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000


@pytest.mark.timeout(120)
def test_cli_sweep(tmp_path):
    out = tmp_path / "o"
    assert main(["bench", "--scans", "8", "--out", str(out), "--no-progress",
                 "--sweep", "smsm.split_distance=0.1,0.12"]) == 0
    sweep = (out / "sweep.md").read_text()
    assert "smsm.split_distance=0.1 " in sweep and "smsm.split_distance=0.12 " in sweep


# --------------------------------------------------------------------------- real logs (PLE protocol)

def _wall(x0, x1, y, n_points=10):
    """A Line along y = ``y`` from x0 to x1 (one segment), as any method returns one."""
    start, end = np.array([x0, y]), np.array([x1, y])
    return Line(r=abs(y), alpha=math.copysign(math.pi / 2, y), indices=np.arange(n_points), start=start, end=end,
                covariance=np.eye(2), n_points=n_points, segments=(Segment(start, end, np.arange(n_points)),))


def _wall_with_a_hole():
    # A wall y = 2 seen over beams 60..120 deg; the beam at 90 deg goes through a hole and
    # returns from 5 m; the beam at 100 deg returns 1 cm behind the wall; the beams at 30
    # and 150 deg (off the wall) and one no-return are valid / not valid but meet nothing.
    angles = np.deg2rad([30.0, 70.0, 80.0, 90.0, 100.0, 110.0, 150.0, 85.0])
    ranges = 2.0 / np.sin(angles)
    ranges[0], ranges[6] = 4.0, 3.0
    ranges[3] = 5.0
    ranges[4] += 0.01
    ranges[7] = np.nan
    line = _wall(2.0 / math.tan(math.radians(60)), 2.0 / math.tan(math.radians(120)), 2.0)
    return ranges, angles, line


def test_ray_cast_errors_of_a_wall_with_a_hole():
    ranges, angles, line = _wall_with_a_hole()
    dr, valid = ray_errors(ranges, angles, [line], max_range=8.0)
    assert valid.tolist() == [True] * 7 + [False]
    assert dr[3] == pytest.approx(5.0 - 2.0)  # through the hole: its range minus the wall's
    assert dr[4] == pytest.approx(0.01)
    assert dr[1] == pytest.approx(0.0, abs=1e-12) and dr[2] == pytest.approx(0.0, abs=1e-12)
    assert np.isnan(dr[[0, 6, 7]]).all()  # off the wall, and no return
    tally = PLETally()
    tally.add(dr, valid, [line])
    s = tally.summary()
    assert s["f"] == pytest.approx(5 / 7)  # 5 of the 7 valid rays meet the segment
    assert s["rmse_mm"] == pytest.approx(1e3 * math.sqrt((3.0**2 + 0.01**2) / 5))
    assert s["far_per_scan"] == 1 and s["lines_per_scan"] == 1 and s["segments_per_scan"] == 1
    assert FAR_DR == 0.5


def test_a_ray_beyond_the_logs_max_range_is_not_valid():
    assert valid_rays(np.array([np.nan, -0.1, 0.0, 5.0, 8.182, 8.183]), 8.182).tolist() == [
        False, False, True, True, True, False]
    ranges, angles, line = _wall_with_a_hole()
    dr, valid = ray_errors(ranges, angles, [line], max_range=4.5)  # the 5 m ray through the hole
    assert not valid[3] and np.isnan(dr[3]) and np.count_nonzero(valid) == 6
    rules = RangeRules(max_range=80.99)
    assert carmen_max_range(rules)[0] == 80.99
    cm = RangeRules(resolution=0.01, peak=81.83)  # intel-lab: whole cm, no PARAM
    assert carmen_max_range(cm)[0] == pytest.approx(81.82)
    mm = RangeRules(resolution=0.001, peak=8.191)  # laserazos: mm, 8 m mode
    assert carmen_max_range(mm)[0] == pytest.approx(8.182)
    assert carmen_max_range(RangeRules(resolution=0.0, peak=3.0))[0] == math.inf


def test_run_real_logs_evaluates_every_method_and_the_rays_all_meet():
    ranges, angles, _ = _wall_with_a_hole()
    log = RealLog("hole", [RealScan(ranges, angles, 8.0, "scan 0")] * 3, 3, "test")
    result = run_real_logs([log], {"smsm": None, "iepf": None}, progress=False)
    for m in ("smsm", "iepf"):
        s = result.tallies["hole"][m].summary()
        assert s["scans"] == 3 and s["errors"] == 0 and 0.0 <= s["f"] <= 1.0
        assert len(result.tallies["hole"][m].times) == 3
    sq, n = result.common["hole"]["smsm"]
    assert n == result.common["hole"]["iepf"][1]


def test_sample_indices_seeded_and_in_file_order():
    a = sample_indices(100, 10, seed=3)
    assert a.tolist() == sorted(a.tolist()) and len(set(a.tolist())) == 10
    assert a.tolist() == sample_indices(100, 10, seed=3).tolist() != sample_indices(100, 10, seed=4).tolist()
    assert sample_indices(5, 10).tolist() == sample_indices(5, None).tolist() == [0, 1, 2, 3, 4]


@pytest.mark.timeout(180)
def test_cli_real_data_writes_the_ple_table_and_figures(tmp_path, capsys, shared_data):
    out = tmp_path / "o"
    assert main(["bench", "--scans", "3", "--no-conditions", "--out", str(out), "--no-progress",
                 "--methods", "wsac,smsm,iepf", "--real-data", str(shared_data), "--real-scans", "3"]) == 0
    text = capsys.readouterr().out
    real = (out / "real.md").read_text()
    assert real.strip() in text
    for log in ("intel-lab.clf.gz", "fr079.clf.gz", "laserazos-sm3.clf.gz", "lms200-real-38400.bin"):
        for m in ("WSAC", "SMSM", "IEPF"):
            assert f"| {log} | {m} | 3 |" in real
    for m in ("WSAC", "SMSM", "IEPF"):
        assert f"| **mean over logs** | {m} | 12 |" in real
    assert "| quoted, not measured here | ROS extractor (kam3k/laser_line_extraction, C++) | - | 121 | 0.577 | 0.5 |" in real
    assert "3 random scans per log (seed 0" in real
    assert "fr079.clf.gz: 4791 scans, max range PARAM robot_front_laser_max 80.99 m" in real
    assert "lms200-real-38400.bin: 227 scans, max range LMS2xx measuring mode's maximum 16.374 m" in real
    assert "lms2xx-b0-361-mm.bin (1 scan: fewer than 20" in real
    for png in ("real.png", "real-summary.png"):
        data = (out / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


@pytest.mark.timeout(120)
def test_cli_real_data_evaluates_a_cut_log_up_to_the_cut_and_counts_malformed_lines(tmp_path, capsys, shared_data):
    logs = tmp_path / "logs"
    logs.mkdir()
    whole = (shared_data / "intel-lab.clf.gz").read_bytes()
    (logs / "cut.clf.gz").write_bytes(whole[:len(whole) // 2])
    text = gzip.decompress(whole).decode("ascii").splitlines()
    flaser = [i for i, line in enumerate(text) if line.startswith("FLASER")]
    text[flaser[3]] = "FLASER 180 1.0 2.0"  # a line cut short
    (logs / "malformed.clf").write_text("\n".join(text) + "\n")
    assert main(["bench", "--scans", "1", "--no-conditions", "--out", str(tmp_path / "o"), "--no-progress",
                 "--methods", "iepf", "--real-data", str(logs), "--real-scans", "2"]) == 0
    real = (tmp_path / "o" / "real.md").read_text()
    assert "| cut.clf.gz | IEPF | 2 |" in real and "| malformed.clf | IEPF | 2 |" in real
    n = int(real.split("cut.clf.gz: ")[1].split(" scans")[0])
    assert 20 <= n < 910 and "(ends early (EOFError" in real
    assert "malformed.clf: 909 scans (skipped 1 malformed FLASER lines: wrong field count 1)" in real


def test_load_real_logs_counts_one_recording_in_two_files_once(tmp_path, shared_data):
    from service.commands.bench import load_real_logs

    data = (shared_data / "laserazos-sm3.clf.gz").read_bytes()
    (tmp_path / "a.clf.gz").write_bytes(data)
    (tmp_path / "b.clf").write_bytes(gzip.decompress(data))  # the same scans, uncompressed
    logs, skipped = load_real_logs(tmp_path, n=2)
    assert [log.name for log in logs] == ["a.clf.gz"] and len(logs[0].scans) == 2
    assert skipped == ["b.clf (the same 778 scans as a.clf.gz)"]


def test_cli_real_data_without_logs_exits_2(tmp_path):
    (tmp_path / "notes.txt").write_text("no log here\n")
    proc = cli("bench", "--scans", "1", "--no-conditions", "--no-progress", "--methods", "iepf",
               "--out", str(tmp_path / "o"), "--real-data", str(tmp_path), timeout=120)
    assert proc.returncode == 2
    assert f"--real-data: no log in {tmp_path}" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("argv, message", [
    (["--sweep", "wsac.nope=1"], "wsac has no parameter 'nope'"),
    (["--methods", "wsac,hough"], "--methods takes a comma-separated list"),
    (["--sigma", "3"], "--sigma must be metres"),
    (["--real-data", "/nonexistent/dir"], "--real-data: /nonexistent/dir is not a directory"),
])
def test_cli_bad_options_exit_2_without_traceback(tmp_path, argv, message):
    proc = cli("bench", "--scans", "2", "--no-conditions", "--no-progress", "--out", str(tmp_path),
               *argv, timeout=120)
    assert proc.returncode == 2
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr


def test_report_text_is_for_users(small_run):
    text = format_report(small_run, [small_run])
    assert "issue" not in text.lower()
    assert "not ahead on beats" not in text
    bars = [("mean abs dr <= 1.5 x CRB on every wall", "worst 1.6x; fails on walls [3]", False),
            ("detection >= 99.5 % (walls with >= 15 clean readings)", "worst 98 %; ...", TOO_FEW),
            ("beats SMSM on every wall in mean abs dr (scans where both match it)",
             "not ahead on walls [1, 6]", False)]
    assert condition_line("sigma 5 cm", bars, "smsm") == (
        "- sigma 5 cm: WSAC fails mean abs dr <= 1.5 x CRB on every wall (worst 1.6x; fails on "
        "walls [3]); too few samples to judge detection >= 99.5 % (walls with >= 15 clean "
        "readings); not ahead of SMSM (the paper's claim, a bar only in the paper's setting) in "
        "mean abs dr (scans where both match it) on walls [1, 6]")


def test_a_small_run_says_so_and_fails_a_bar_only_on_enough_samples(small_run):
    text = format_report(small_run)
    assert "Small sample: 100 scans (the paper's experiment has 1000)" in text
    need = MIN_SAMPLES["detection_pct"]
    assert verdict({7: need - 1}, "detection_pct")[1] == TOO_FEW  # one miss would decide it
    assert verdict({7: need, 9: 3}, "detection_pct") == ("fails on walls [7]", False)
    assert verdict({}, "dr_over_crb") == ("", True)
    assert "too few to judge" in format_bars([("p99 <= 2 ms per scan", "4 ms", TOO_FEW)])
    # At 100 scans some walls have enough matched scans for a verdict on their mean error
    # and some have not: the rule decides real cases.
    matched = [len(t.dr) for t in small_run.methods["wsac"].walls.values() if t.eligible]
    assert min(matched) < MIN_SAMPLES["dr_over_crb"] <= max(matched)


def test_the_sweep_examples_are_accepted(capsys):
    import re

    with pytest.raises(ValueError) as err:
        parse_sweep("garbage")
    suggested = re.search(r"e\.g\. (\S+)\)", str(err.value)).group(1)
    assert suggested == sweep_example()
    assert parse_sweep(suggested)[:2] == ("wsac", "t_sigma")
    with pytest.raises(SystemExit):
        main(["bench", "--help"])
    in_help = re.findall(r"\b(\w+\.\w+=[\d.,]*\d)", " ".join(capsys.readouterr().out.split()))
    assert len(in_help) >= 2
    for spec in in_help:
        parse_sweep(spec)


def test_bench_without_out_writes_to_the_user_cache_not_the_current_dir(tmp_path, monkeypatch, capsys):
    checkout = tmp_path / "checkout"
    checkout.mkdir()
    monkeypatch.chdir(checkout)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    assert main(["bench", "--scans", "2", "--no-conditions", "--no-progress", "--methods", "smsm"]) == 0
    out = tmp_path / "cache" / "scanlines" / "bench"
    assert (out / "bench.md").is_file() and (out / "bench.png").is_file()
    assert list(checkout.iterdir()) == []
    assert f"wrote {out / 'bench.md'}" in capsys.readouterr().out
