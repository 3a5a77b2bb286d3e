"""Golden lines: each method's extractor (WSAC's kernel interpreted and compiled, SMSM, IEPF)
gives, on a fixed set of scans and seeds, exactly the lines the code gave when the fixture
was written (tests/data/golden_lines.npz; last written with WSAC's one-kernel rewrite, issue
8). Pins behaviour across edits meant to change none.

The scans are stored in the fixture (12 of the synthetic benchmark's paper setting, 3 cm,
20 % spurious, and 6 real ones from the CARMEN logs), so neither a change of the simulated
world nor a missing ../shared/data changes what is compared. The extractors are called
directly, not through ``extract_lines``, whose post-processing may legitimately change.

Regenerate (only for a deliberate behaviour change): ``python tests/test_golden_lines.py --write``.
"""

from __future__ import annotations

import functools
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from mapping.iepf import IEPFParams, extract_iepf
from mapping.smsm import SMSMParams, extract_smsm
from mapping.wsac import WSACParams, extract_wsac

FIXTURE = Path(__file__).parent / "data" / "golden_lines.npz"
HAS_NUMBA = importlib.util.find_spec("numba") is not None
EXTRACTORS = {
    "wsac-interpreted": (functools.partial(extract_wsac, compiled=False), WSACParams()),
    "wsac-compiled": (functools.partial(extract_wsac, compiled=True), WSACParams()),
    "smsm": (extract_smsm, SMSMParams()),
    "iepf": (extract_iepf, IEPFParams()),
}


def line_record(lines) -> dict[str, np.ndarray]:
    """The lines of one scan as flat arrays: (r, alpha, n_points) per line, every line's
    indices and segment ends concatenated, with per-line counts to split them."""
    segs = [s for line in lines for s in line.segments]
    return {
        "r_alpha": np.array([[ln.r, ln.alpha] for ln in lines], dtype=float).reshape(-1, 2),
        "n_points": np.array([ln.n_points for ln in lines], dtype=np.int64),
        "indices": np.concatenate([np.asarray(ln.indices, dtype=np.int64) for ln in lines]) if lines
        else np.empty(0, np.int64),
        "n_segments": np.array([len(ln.segments) for ln in lines], dtype=np.int64),
        "segment_ends": np.array([[*s.start, *s.end] for s in segs], dtype=float).reshape(-1, 4),
    }


def run(name: str, ranges: np.ndarray, angles: np.ndarray, seed: int) -> dict[str, np.ndarray]:
    extract, params = EXTRACTORS[name]
    return line_record(extract(ranges, angles, params, np.random.default_rng(seed)))


def _write() -> None:  # pragma: no cover - fixture generation
    from mapping.carmen import read_carmen
    from service.benchmark.synthetic import BenchConfig, simulate

    config = BenchConfig(scans=12, seed=7)
    scans = [(s.ranges, config.angles()) for s in simulate(config)]
    data = Path(__file__).resolve().parents[2] / "shared" / "data"
    for log in ("intel-lab.clf.gz", "fr079.clf.gz", "laserazos-sm3.clf.gz"):
        real = list(read_carmen(data / log, limit=400))
        scans += [(real[i].ranges, real[i].angles) for i in (150, 350)]
    out = {}
    for k, (ranges, angles) in enumerate(scans):
        out[f"scan{k}_ranges"], out[f"scan{k}_angles"] = ranges, angles
        for name in EXTRACTORS:
            for key, value in run(name, ranges, angles, 1000 + k).items():
                out[f"scan{k}_{name}_{key}"] = value
    assert len(scans) == N_SCANS
    np.savez_compressed(FIXTURE, **out)


N_SCANS = 18  # 12 synthetic + 2 from each of the 3 logs


@pytest.mark.parametrize("name", list(EXTRACTORS))
@pytest.mark.parametrize("k", range(N_SCANS))
def test_lines_equal_the_golden_record(k, name):
    if name == "wsac-compiled" and not HAS_NUMBA:
        pytest.skip("numba not installed: the compiled kernel is not available")
    golden = np.load(FIXTURE)
    got = run(name, golden[f"scan{k}_ranges"], golden[f"scan{k}_angles"], 1000 + k)
    for key, value in got.items():
        want = golden[f"scan{k}_{name}_{key}"]
        assert value.shape == want.shape, f"scan {k} {name} {key}: shape {value.shape} != golden {want.shape}"
        if value.dtype.kind == "f":
            np.testing.assert_allclose(value, want, rtol=0, atol=1e-9, err_msg=f"scan {k} {name} {key}")
        else:
            np.testing.assert_array_equal(value, want, err_msg=f"scan {k} {name} {key}")


if __name__ == "__main__":
    if sys.argv[1:] == ["--write"]:
        _write()
