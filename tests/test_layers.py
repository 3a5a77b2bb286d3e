"""The package layers (``[tool.importlinter]`` in pyproject.toml) hold, and what ``run`` loads.

driver and mapping are libraries independent of each other and of the project; fixtures
builds on driver; service sits on top. A forbidden import put into a copy of the tree
breaks the contracts (so the check can fail), and ``scanlines run``'s wiring does not load
the benchmark's plotting and progress libraries.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("driver", "mapping", "fixtures", "service")
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def lint_imports(cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    if not LINT_IMPORTS.exists():
        pytest.fail(f"{LINT_IMPORTS} is missing: install the test extra (pip install -e '.[test]')")
    # --no-cache: nothing is written into the tree being checked.
    return subprocess.run([str(LINT_IMPORTS), "--no-cache", "--no-logo", "pyproject.toml"], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=120)


def test_the_import_contracts_hold():
    done = lint_imports(ROOT)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "0 broken" in done.stdout
    assert "5 kept" in done.stdout  # every contract of pyproject.toml was checked


@pytest.mark.parametrize(("module", "statement", "contract"), [
    ("mapping/line.py", "import matplotlib.pyplot", "mapping imports no plotting"),
    ("mapping/fit.py", "from fixtures import world", "service > fixtures > driver | mapping"),
    ("mapping/cost.py", "import driver.scan", "service > fixtures > driver | mapping"),
    ("driver/scan.py", "from service import payloads", "service > fixtures > driver | mapping"),
    ("fixtures/world.py", "from mapping.line import Line", "fixtures use driver only"),
    ("service/payloads.py", "import psutil", "no package of the project imports psutil"),
])
def test_a_forbidden_import_breaks_a_contract(tmp_path, module, statement, contract):
    for package in PACKAGES:
        shutil.copytree(ROOT / package, tmp_path / package,
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    target = tmp_path / module
    # Inside a function, as the project's lazy imports are: the contracts see those too.
    target.write_text(target.read_text() + f"\n\ndef _forbidden():\n    {statement}\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}  # the copy, not the checkout
    done = lint_imports(tmp_path, env)
    assert done.returncode == 1, done.stdout + done.stderr
    assert f"{contract}" in done.stdout and "1 broken" in done.stdout, done.stdout
    assert module.removesuffix(".py").replace("/", ".") in done.stdout


def test_scanlines_run_does_not_load_plotting_or_progress_libraries():
    # A fresh interpreter: the CLI's parser with every command registered, ``run`` parsed, and
    # every module ``run`` wires (device session, emulator, extraction, pipeline, sinks).
    code = """
import sys
import service.cli
args = service.cli.build_parser().parse_args(["run", "--method", "wsac"])
assert args.func.__module__ == "service.commands.run", args.func
import driver.session, fixtures.emulator, mapping, service.pipeline, service.warmup
import service.sinks.zenoh_sink, service.sinks.rerun_sink
from mapping import extract_lines
print(sorted(m for m in ("matplotlib", "tqdm") if m in sys.modules))
"""
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


def test_the_benchmark_is_not_part_of_mapping():
    # The harness lives in service.benchmark; mapping keeps no module that runs it.
    assert not (ROOT / "mapping" / "bench.py").exists()
    assert not (ROOT / "mapping" / "furnished_bench.py").exists()
    import service.benchmark.synthetic as synthetic

    assert synthetic.run_benchmark.__module__ == "service.benchmark.synthetic"
