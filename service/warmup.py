"""WSAC's compiled backend, made ready without stalling the stream.

numba compiles WSAC's kernels on their first call (15-40 s on a 2-core machine) and
keeps them in its on-disk cache (``cache=True``; ``NUMBA_CACHE_DIR`` if set, else
``mapping/__pycache__``). Loading them from that cache still holds the GIL for
a few hundred ms (seconds on a loaded machine), which would starve the driver's
reader and the worker if scans were already streaming. So :class:`NumbaWarmup`
asks a child first::

    NumbaWarmup.start() ──► child: python -m service.warmup   (its own interpreter and GIL,
          │                   niced): prints "warm" (numba's cache index holds the kernels)
          │                   or "cold", then runs every kernel specialisation the live path
          │                   calls, filling the cache; exit 0 = ready
          ▼
    monitor thread: loads the kernels from the cache in this process, then
          LineExtractor.use_backend("compiled"): one reference swap, taken by the worker
          between two scans.

    Pipeline.start() ──► settle(): "warm" -> wait until loaded and switched, THEN start the
                         source: the stall comes before the first scan exists;
                         "cold" -> start the source at once: stream on the interpreted
                         kernel (the same lines, 20-50 ms per scan) until the switch.

A spawned interpreter, not a fork: the daemon's Zenoh session must not be forked.
If numba is missing or the child fails, the extractor stays interpreted and one log
line says why. Setting ``SCANLINES_WARMUP_FAIL=1`` in the child's environment
makes it fail on purpose (tests, and to check that failure path by hand).
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("scanlines")

#: In the child's environment: exit non-zero before compiling (forces the failure path).
FAIL_ENV = "SCANLINES_WARMUP_FAIL"

#: Child exit statuses (besides 0 = kernels compiled and cached).
EXIT_NO_NUMBA = 3
EXIT_FORCED = 4
EXIT_ERROR = 5
EXIT_PARENT_GONE = 6


@dataclass(frozen=True)
class _WarmupScan:
    """Scan-like: the fields LineExtractor reads."""

    ranges: np.ndarray
    angles: np.ndarray
    sequence: int


def representative_scans() -> list[_WarmupScan]:
    """Synthetic scans that reach every numba specialisation the live path calls.

    numba compiles one machine-code version per argument *type*: the scan length does
    not matter, but a read-only array is another type than a writable one. The driver
    hands read-only ranges and angles (``driver.scan``), a replayed CARMEN log writable
    ones, so both kinds are here, for the 361- and 181-reading variants: a 4 m x 3 m
    room seen off-centre, with noise, no-returns and spurious readings so every
    stage of WSAC runs.
    """
    rng = np.random.default_rng(0)
    out = []
    for n in (361, 181):
        angles = np.linspace(0.0, np.pi, n)
        with np.errstate(divide="ignore"):
            ranges = np.minimum.reduce([np.abs(2.5 / np.cos(angles)), np.abs(3.0 / np.sin(angles))])
        ranges = np.minimum(ranges, 30.0) + rng.normal(0.0, 0.01, n)
        spurious = rng.random(n) < 0.1
        ranges[spurious] *= rng.uniform(0.2, 0.9, spurious.sum())
        ranges[rng.random(n) < 0.03] = np.nan
        for ranges_ro in (True, False):
            for angles_ro in (True, False):
                r, a = ranges.copy(), angles.copy()
                r.flags.writeable = not ranges_ro
                a.flags.writeable = not angles_ro
                out.append(_WarmupScan(r, a, len(out)))
    return out


class LineExtractor:
    """``scan -> list[mapping.Line]`` through ``mapping.extract_lines``, seeded by the scan's
    sequence (a replay gives the same lines every time), with WSAC's kernel switchable while
    it runs.

    ``backend``: "interpreted" or "compiled" (WSAC's one kernel, run by Python or compiled by
    numba: the same lines; for ``method="wsac"``; None for the other methods).
    :meth:`use_backend` swaps it by one reference assignment, so a scan already being
    extracted finishes the way it started and the next one uses the new. Should the compiled
    kernel raise on a scan, that scan is redone interpreted (same draws, same lines) and the
    extractor stays interpreted.
    """

    def __init__(self, method: str = "wsac", backend: str = "interpreted") -> None:
        self.method = method
        self._backend = backend if method == "wsac" else None

    @property
    def backend(self) -> str | None:
        return self._backend

    def use_backend(self, backend: str) -> None:
        if self.method == "wsac":
            self._backend = backend

    def extract(self, scan: Any, backend: str | None) -> list:
        from mapping import extract_lines

        return extract_lines(np.asarray(scan.ranges, dtype=float), np.asarray(scan.angles, dtype=float),
                             method=self.method, seed=int(scan.sequence) & 0xFFFFFFFF,
                             compiled=backend == "compiled")

    def __call__(self, scan: Any) -> list:
        backend = self._backend
        if backend != "compiled":
            return self.extract(scan, backend)
        try:
            return self.extract(scan, backend)
        except Exception as exc:
            lines = self.extract(scan, "interpreted")  # a bad scan raises here too
            if self._backend == backend:
                self._backend = "interpreted"
                log.warning("WSAC: the compiled kernel failed on scan %s (%s: %s); back to the interpreted one",
                            getattr(scan, "sequence", "?"), type(exc).__name__, exc)
            return lines


class NumbaWarmup:
    """Prepares WSAC's compiled kernel in a child process, then switches ``extractor`` to it.

    ``start(on_event)`` returns at once. ``on_event(level, message)`` is called (from the
    monitor thread) once with the outcome. ``done`` is set when it is decided; ``outcome`` is
    then "compiled" (switched) or "interpreted" (kept; ``reason`` says why, "" if stopped).
    ``child_env``: extra environment variables for the child (tests set ``NUMBA_CACHE_DIR``
    or ``SCANLINES_WARMUP_FAIL``). ``timeout``: seconds before a child that has not
    finished is killed. ``nice``: the child's niceness increment, so compiling takes the
    CPU the stream leaves. ``tracking``: the line map's and the registration's compiled
    kernels too (:func:`load_tracking_kernels`: the child compiles them after WSAC's, this
    process loads them before ``done``, so with a warm cache the worker never meets an
    uncompiled one); their failure is logged and leaves WSAC's switch alone.
    """

    def __init__(self, extractor: LineExtractor, *, child_env: dict[str, str] | None = None,
                 timeout: float = 600.0, nice: int = 10, tracking: bool = False) -> None:
        self.extractor = extractor
        self.tracking = tracking
        self.child_env = dict(child_env or {})
        self.timeout = timeout
        self.nice = nice
        self.done = threading.Event()
        #: Set once the child has said whether numba's cache holds the kernels (``cached``).
        self.verdict = threading.Event()
        self.cached: bool | None = None
        self.outcome = extractor.backend
        self.reason = ""
        #: Seconds: the child (compile or cache check), then loading the kernels in this process.
        self.child_s: float | None = None
        self.load_s: float | None = None
        self._on_event: Callable[[str, str], None] | None = None
        self._proc: subprocess.Popen | None = None
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._monitor, name="wsac-warmup", daemon=True)

    def start(self, on_event: Callable[[str, str], None] | None = None) -> None:
        self._on_event = on_event
        if self.extractor.method != "wsac" or self.extractor.backend == "compiled":
            self.done.set()
            return
        if importlib.util.find_spec("numba") is None:
            self._keep_interpreted("numba is not installed (pip install numba)")
            return
        root = str(Path(__file__).resolve().parent.parent)
        env = os.environ | self.child_env
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        self._t0 = time.monotonic()
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "service.warmup", "--parent", str(os.getpid()), "--nice", str(self.nice),
                 *(["--tracking"] if self.tracking else [])],
                stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=root,
                start_new_session=True,  # a Ctrl-C in the terminal is the daemon's to handle, not the child's
            )  # fmt: skip
        except OSError as exc:
            self._keep_interpreted(f"could not start {sys.executable}: {exc}")
            return
        self._thread.start()

    def settle(self, timeout: float) -> bool:
        """Call before the source starts. When numba's cache holds the kernels, wait (at most
        ``timeout`` s in all) until they are loaded here and the extractor is switched, so the
        stall of loading them (a few hundred ms of held GIL, more on a busy machine) comes
        before the first scan; when they must be compiled first, return as soon as the child
        says so and stream interpreted. True if the extractor is compiled."""
        deadline = time.monotonic() + timeout
        if not self.done.is_set() and self._thread.is_alive():
            self.verdict.wait(timeout)
            if self.cached:
                log.info("WSAC: loading the cached numba kernels before streaming")
                if not self.done.wait(max(0.0, deadline - time.monotonic())):
                    log.info("WSAC: the cached kernels are not loaded after %.0f s; streaming on the "
                             "interpreted kernel meanwhile", timeout)
        return self.extractor.backend == "compiled"

    def stop(self, timeout: float = 2.0) -> None:
        """Kill the child if it is still compiling; wait for the monitor thread."""
        self._stopping.set()
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.kill()
        if self._thread.is_alive():
            self._thread.join(timeout)

    # -- monitor thread -------------------------------------------------------------

    def _emit(self, level: int, message: str) -> None:
        log.log(level, "%s", message)
        if self._on_event is not None:
            with contextlib.suppress(Exception):  # a sink's trouble is not the warm-up's
                self._on_event("info" if level <= logging.INFO else "warn", message)

    def _keep_interpreted(self, why: str) -> None:
        self.outcome, self.reason = "interpreted", why
        self.verdict.set()
        if not self._stopping.is_set():
            self._emit(logging.WARNING, f"WSAC: staying on the interpreted kernel (the same lines, slower): {why}")
        self.done.set()

    def _monitor(self) -> None:
        proc = self._proc
        assert proc is not None
        stderr: list[str] = []
        drain = threading.Thread(target=lambda: stderr.extend(proc.stderr), name="wsac-warmup-stderr",
                                 daemon=True)
        drain.start()
        timed_out = threading.Event()

        def expire() -> None:
            timed_out.set()
            proc.kill()

        timer = threading.Timer(self.timeout, expire)
        timer.daemon = True
        timer.start()
        compiling = False
        for raw in proc.stdout:  # one word: "cold" (compiling now), "warm" (the cache holds them)
            word = raw.strip()
            if word in (b"cold", b"warm") and self.cached is None:
                self.cached = word == b"warm"
                compiling = not self.cached
                if compiling:
                    log.info("WSAC: compiling the numba kernels in the background (first run only); "
                             "using the interpreted kernel meanwhile (the same lines, slower)")
                self.verdict.set()
        rc = proc.wait()
        timer.cancel()
        drain.join(1.0)
        self.child_s = time.monotonic() - self._t0
        if timed_out.is_set():
            self._keep_interpreted(f"the numba warm-up did not finish within {self.timeout:g} s")
            return
        if self._stopping.is_set():
            self._keep_interpreted("")
            return
        if rc != 0:
            last = next((s.strip() for s in reversed([x.decode(errors="replace") for x in stderr]) if s.strip()),
                        "no output")
            self._keep_interpreted(f"the numba warm-up process failed (exit status {rc}): {last}")
            return
        t1 = time.monotonic()
        try:
            # The child filled the cache; loading every specialisation here, on this thread,
            # means the worker never meets an uncompiled one.
            # While scans stream (after a compile), pause between kernels so the reader and
            # the worker get the GIL; before streaming (cache warm) there is no one to wait for.
            load_kernels(self.extractor.method, pause=0.0 if self.cached else 0.01)
        except Exception as exc:  # noqa: BLE001 - whatever it is, the interpreted kernel still works
            self._keep_interpreted(f"loading the compiled kernels failed: {type(exc).__name__}: {exc}")
            return
        self.load_s = time.monotonic() - t1
        if self._stopping.is_set():
            self._keep_interpreted("")
            return
        self.extractor.use_backend("compiled")
        self.outcome = "compiled"
        if self.tracking:
            try:
                load_tracking_kernels()
            except Exception as exc:  # noqa: BLE001 - tracking then compiles on its first scan
                log.warning("tracking: loading its compiled kernels failed: %s: %s", type(exc).__name__, exc)
        self.verdict.set()
        if compiling:
            self._emit(logging.INFO, f"WSAC: switched to the compiled kernel after {self.child_s + self.load_s:.1f} s "
                       f"(compiled in {self.child_s:.1f} s, loaded in {self.load_s:.1f} s)")
        else:
            self._emit(logging.INFO, f"WSAC: using the compiled kernel (cached, ready in "
                       f"{self.child_s + self.load_s:.1f} s)")
        self.done.set()


def load_kernels(method: str = "wsac", pause: float = 0.0) -> None:
    """Run every representative scan through the compiled kernel (compiles, or loads from cache),
    sleeping ``pause`` seconds between two (lets other threads have the GIL)."""
    extractor = LineExtractor(method)
    for scan in representative_scans():
        extractor.extract(scan, "compiled")
        if pause:
            time.sleep(pause)


def load_tracking_kernels() -> None:
    """Compile (or load from numba's cache) the kernels of tracking in this process, where
    mapping has them: ``mapping.linemap.compile_kernels()`` (the line map's),
    ``mapping.registration.load_compiled()`` (the registration's fast path) and
    ``mapping.scanmatch.load_compiled()`` (the dense refinement's)."""
    import mapping.linemap
    import mapping.registration
    import mapping.scanmatch

    for module, name in ((mapping.linemap, "compile_kernels"), (mapping.registration, "load_compiled"),
                         (mapping.scanmatch, "load_compiled")):
        load = getattr(module, name, None)
        if load is not None:
            load()


def kernels_cached() -> bool:
    """Whether numba's on-disk cache holds current kernels for WSAC's entry points, judged from
    its index files without compiling or loading anything (an index written for another
    version of the source counts as empty). False if numba's cache cannot be read."""
    from mapping.wsac import compiled_kernels

    try:
        return all(bool(k._cache._cache_file._load_index())  # numba's own freshness check
                   for k in compiled_kernels())
    except Exception:  # noqa: BLE001 - a numba without these internals: say "compile"
        return False


def _watch_parent(parent: int) -> None:
    while True:
        if os.getppid() != parent:
            os._exit(EXIT_PARENT_GONE)  # the daemon is gone: no one needs the kernels
        time.sleep(0.5)


def _child_main(argv: list[str]) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m service.warmup",
                                 description="Compile WSAC's numba kernels into numba's on-disk cache.")
    ap.add_argument("--parent", type=int, default=None, help="exit when this process is gone")
    ap.add_argument("--nice", type=int, default=0, help="niceness increment")
    ap.add_argument("--tracking", action="store_true", help="compile tracking's kernels too")
    args = ap.parse_args(argv)
    if args.parent is not None:
        threading.Thread(target=_watch_parent, args=(args.parent,), daemon=True).start()
    if args.nice:
        with contextlib.suppress(OSError):
            os.nice(args.nice)
    if os.environ.get(FAIL_ENV):
        print(f"failing on purpose: {FAIL_ENV} is set", file=sys.stderr)
        return EXIT_FORCED
    try:
        from mapping.wsac import compiled_kernels

        compiled_kernels()
    except ImportError as exc:
        print(f"numba is not importable: {exc}", file=sys.stderr)
        return EXIT_NO_NUMBA
    try:
        print("warm" if kernels_cached() else "cold", flush=True)
        load_kernels()
    except Exception as exc:  # noqa: BLE001 - the parent logs the last stderr line
        print(f"{type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_ERROR
    if args.tracking:
        try:
            load_tracking_kernels()
        except Exception as exc:  # noqa: BLE001 - WSAC's kernels are ready all the same
            print(f"tracking kernels: {type(exc).__name__}: {exc}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1:]))
