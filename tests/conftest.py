"""Shared test fixtures, and the check that the suite writes nothing into the checkout.

The helpers the tests share (``wait_until``, ``free_port``, ``cli``, ``daemon``, ...) are in
``tests/_helpers.py``.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from tests._helpers import REPO

#: The project's shared material (real recordings, protocol sheet), beside the checkout.
SHARED = Path(os.environ.get("SCANLINES_SHARED", REPO.parent / "shared"))
DATA = SHARED / "data"

__all__ = ["REPO", "SHARED", "DATA"]


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not DATA.is_dir():
        pytest.skip(f"shared data not found at {DATA} (set SCANLINES_SHARED)")
    return DATA


#: What a run may leave in the checkout: Python's and numba's caches (numba keeps the
#: compiled WSAC kernels in ``mapping/__pycache__``), pytest's, hypothesis' example
#: database, the virtualenv and the egg-info of the editable install.
RUN_CACHES = ("__pycache__", ".pytest_cache", ".hypothesis", ".ruff_cache", ".venv")

#: Set by ``python -m tests.test_rerun_sink --write``: a run asked to write the README's
#: screenshot, so not checked for writes.
WRITES_ASKED_ENV = "SCANLINES_UPDATE_SCREENSHOT"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Files with slow tests (``@pytest.mark.slow``) first, each file's tests in their order:
    the workers of a parallel run (``--dist loadfile --no-loadscope-reorder``) then finish
    together instead of one starting a long file last. The same order in every worker (xdist needs that)."""
    slow_files = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow_files)


def checkout_status() -> frozenset[str] | None:
    """The checkout's ``git status --porcelain`` entries, ignored files included (a file
    written into the tree is a write even where ``.gitignore`` hides it), less the caches
    of :data:`RUN_CACHES`; None outside a git checkout."""
    try:
        proc = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--ignored"],
                              capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if proc.returncode != 0:
        return None

    def is_cache(entry: str) -> bool:
        parts = Path(entry[3:].strip('"')).parts
        return any(p in RUN_CACHES or p.endswith(".egg-info") for p in parts)

    return frozenset(e for e in proc.stdout.splitlines() if not is_cache(e))


def is_xdist_worker(config: pytest.Config) -> bool:
    return hasattr(config, "workerinput")


def pytest_sessionstart(session: pytest.Session) -> None:
    if not is_xdist_worker(session.config) and os.environ.get(WRITES_ASKED_ENV) != "1":
        session.config.stash[_STATUS_BEFORE] = checkout_status()


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """The suite writes nothing into the checkout: what ``git status`` shows afterwards is
    what it showed before (a check of the whole run, on the controller when distributed)."""
    if is_xdist_worker(session.config):
        return
    before = session.config.stash.get(_STATUS_BEFORE, None)
    after = checkout_status()
    if before is None or after is None or after == before:
        return
    changed = sorted(after ^ before)
    session.config.stash[_WROTE] = changed
    session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter, exitstatus: int, config: pytest.Config) -> None:
    changed = config.stash.get(_WROTE, None)
    if changed:
        terminalreporter.section("the suite wrote into the checkout", red=True)
        terminalreporter.line("git status --porcelain changed by the run (write to tmp_path instead):")
        for line in changed:
            terminalreporter.line(f"  {line}")


_STATUS_BEFORE = pytest.StashKey[frozenset[str] | None]()
_WROTE = pytest.StashKey[list[str]]()


@pytest.fixture(scope="session")
def bench_scan():
    """``bench_scan(config, index, world=None)``: the benchmark's scan ``index`` of the run
    ``config`` describes, equal to ``simulate(config, world)[index]`` but made directly
    (:func:`fixtures.world.path_scan`: the scans before it are not simulated), for a test
    that needs one scan of a 1000-scan run. Ground truth as ``simulate`` makes it
    (pinned by tests/test_world.py)."""
    import dataclasses

    from fixtures.world import NoiseModel, paper_world, path_scan
    from mapping.fit import tls_params
    from service.benchmark.synthetic import BenchScan, wall_crb_cov

    def make(config, index: int, world=None):
        world = world if world is not None else paper_world()
        noise = NoiseModel(sigma=config.sigma, spurious_fraction=config.spurious,
                           max_range=config.max_range, mixed_fraction=config.mixed)
        angles = config.angles()
        pose, sim = path_scan(world, config.scans, index, angles, noise, config.seed)
        ids = sim.wall_ids.copy()
        for w, line in world.wall_lines().items():
            ids[sim.wall_ids == w] = line
        spurious = sim.spurious | sim.mixed if sim.mixed is not None else sim.spurious
        straight = set(world.wall_ids.tolist())
        seen = [int(w) for w in np.unique(ids[ids > 0]) if int(w) in straight]
        truth = {w: world.wall(w).in_scan_frame(pose) for w in seen}
        clean = ~spurious & np.isfinite(sim.ranges)
        crb = {w: wall_crb_cov(sim.true_ranges[clean & (ids == w)], angles[clean & (ids == w)],
                               config.sigma) for w in truth}
        evidence = {}
        for w in truth:
            on = clean & (ids == w)
            if np.count_nonzero(on) >= 3:
                evidence[w] = tls_params(sim.ranges[on] * np.cos(angles[on]),
                                         sim.ranges[on] * np.sin(angles[on]))
        sim = dataclasses.replace(sim, wall_ids=ids, spurious=spurious)
        return BenchScan(pose, sim.ranges, sim.true_ranges, sim.wall_ids, sim.spurious, truth,
                         crb, evidence)

    return make


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels(tmp_path_factory) -> None:
    """numba's cache holds WSAC's (and the registration's) compiled kernels before any test runs: if it does not (a
    fresh clone, an edited kernel), one ``python -m service.warmup`` compiles them, once per
    run (the workers of a parallel run take turns on a lock; the first compiles, the others
    find them). Without it every worker, and the warm-up child of every daemon a test starts,
    would compile on its own. The warm-up tests use caches of their own."""
    import fcntl
    import importlib.util
    import sys

    if importlib.util.find_spec("numba") is None:
        return
    # Asked in a child: the cache that matters is the one the daemons' warm-up children
    # use (this process's numba may have been pointed at a test's own cache).
    cached = [sys.executable, "-c", "import sys; from service.warmup import kernels_cached; "
              "sys.exit(0 if kernels_cached() else 1)"]
    base = tmp_path_factory.getbasetemp()
    shared = base.parent if base.name.startswith("popen-gw") else base  # xdist: one per worker
    with open(shared / "numba-warmup.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        # The registration's compiled fast path (mapping._registration_numba) and the line
        # map's kernels (mapping._linemap_kernel): compiled by one child once per run, or
        # loaded from the same cache; beside WSAC's (two cores: the two compiles overlap).
        tracking = subprocess.Popen([sys.executable, "-c", "from mapping.registration import load_compiled; "
                                     "from mapping.linemap import compile_kernels; load_compiled(); "
                                     "compile_kernels()"], cwd=REPO, stdout=subprocess.DEVNULL,
                                    stderr=subprocess.DEVNULL)
        try:
            if subprocess.run(cached, cwd=REPO, capture_output=True, timeout=120).returncode != 0:
                # Cold (or service.warmup moved: then this fails too, and tests compile as they go).
                subprocess.run([sys.executable, "-m", "service.warmup"], cwd=REPO, capture_output=True,
                               timeout=600)
        finally:
            tracking.wait(600)
