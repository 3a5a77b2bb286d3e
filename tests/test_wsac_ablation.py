"""benchmarks/wsac_ablation.py: every switch reaches the kernel, and the kernel is left as it was."""

from __future__ import annotations

import numpy as np
import pytest

from mapping import WSACParams, _wsac_kernel
from service.benchmark.synthetic import BenchConfig, simulate
from tests._helpers import benchmark_script


@pytest.fixture(scope="module")
def ablation():
    with benchmark_script("wsac_ablation") as module:
        yield module


@pytest.fixture(scope="module")
def paper_scans():
    config = BenchConfig(scans=12, seed=0)
    return simulate(config), config.angles()


def kernel_state() -> dict:
    return {name: value for name, value in vars(_wsac_kernel).items() if not name.startswith("__")}


def line_keys(lines) -> list:
    return [(round(line.r, 9), round(line.alpha, 9),
             tuple(tuple(np.round(np.r_[s.start, s.end], 9)) for s in line.segments)) for line in lines]


def changed_scans(ablation, label, scans, angles) -> list[int]:
    base = WSACParams()
    default, variant = ablation.VARIANTS["default"], ablation.VARIANTS[label]
    return [i for i, scan in enumerate(scans)
            if line_keys(ablation.run_variant(variant, scan.ranges, angles, i, base)[0])
            != line_keys(ablation.run_variant(default, scan.ranges, angles, i, base)[0])]


def test_every_patch_names_a_kernel_attribute_and_is_undone_even_on_error(ablation):
    before = kernel_state()
    for label, variant in ablation.VARIANTS.items():
        assert set(variant.kernel) <= set(before), label
        assert set(variant.params) <= set(WSACParams.__dataclass_fields__), label
        with pytest.raises(RuntimeError), ablation.patched_kernel(variant.kernel):
            for name, value in variant.kernel.items():
                assert getattr(_wsac_kernel, name) is value
            raise RuntimeError
        assert kernel_state() == before, label
    with pytest.raises(AttributeError), ablation.patched_kernel({"NO_SUCH_STAGE": 0}):
        pass
    assert "NO_SUCH_STAGE" not in vars(_wsac_kernel)


def test_the_seed_refit_switch_makes_every_kept_run_a_seed(ablation):
    x = np.linspace(0.0, 3.0, 20)
    y = np.full(20, 2.0)
    rho, phi = np.hypot(x, y), np.arctan2(y, x)
    mem = np.r_[0:6, 12:20].astype(np.int64)  # two runs; the window lies on the second only
    out = [np.empty(20, np.int64) for _ in range(4)]
    n_kept, n_seed = _wsac_kernel._long_runs(x, y, rho, phi, mem, mem.size, 5, 0.09, 12, 19, out[0], out[1])
    assert (n_kept, n_seed) == (14, 8)
    n_kept, n_seed = ablation._long_runs_every_run_a_seed(x, y, rho, phi, mem, mem.size, 5, 0.09, 12, 19,
                                                          out[2], out[3])
    assert (n_kept, n_seed) == (14, 14)
    assert out[3][:14].tolist() == mem.tolist()


@pytest.mark.parametrize("label", ["-seed refit", "-regather", "-piece test", "-reassign", "-completion", "-merge",
                                   "-beam test", "-observation cut", "-observation cut +rule after",
                                   "COMPLETE_MIN_RUN=min_run", "REACH_GATES=1", "LAMBDA_ANGLE=10deg", "MAX_BAND=1",
                                   "free space beyond only"])
def test_each_switch_changes_the_lines_of_some_paper_scan(ablation, paper_scans, label):
    scans, angles = paper_scans
    assert changed_scans(ablation, label, scans, angles), f"{label}: no effect on 12 paper scans: a dead switch"


def test_the_end_test_switch_changes_the_lines_of_some_real_scan(ablation, shared_data):
    # With the beam test in place, the end test rarely changes a paper scan; on real logs it
    # lowers the RMSE (docs/tuning.md).
    from service.commands.bench import carmen_log

    log = carmen_log(shared_data / "intel-lab.clf.gz", 12, seed=0)
    scans = list(log.scans)
    assert changed_scans(ablation, "-end test", scans, scans[0].angles), "-end test: no effect on 12 real scans"


def test_the_cost_keep_switch_keeps_a_line_or_segment_on_a_real_scan(ablation, shared_data):
    from service.commands.bench import carmen_log

    log = carmen_log(shared_data / "laserazos-sm3.clf.gz", 8, seed=0)
    scans = list(log.scans)
    angles = scans[0].angles
    changed = changed_scans(ablation, "-cost keep", scans, angles)
    assert changed, "-cost keep: no effect on 8 real scans: a dead switch"
    base = WSACParams()
    i = changed[0]
    kept = ablation.run_variant(ablation.VARIANTS["-cost keep"], scans[i].ranges, angles, i, base)[0]
    default = ablation.run_variant(ablation.VARIANTS["default"], scans[i].ranges, angles, i, base)[0]
    assert sum(len(line.segments) for line in kept) > sum(len(line.segments) for line in default)
