"""Each fact once: the baud rates, the method names and the breakpoint test have one
definition that every part uses, and each package's public surface is what it lists."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

import driver
import fixtures
import mapping
from driver import messages
from mapping import _wsac_kernel
from mapping.breakpoints import LAMBDA_ANGLE, BreakpointParams, adaptive_breakpoints, max_jump


def test_the_baud_rates_are_the_drivers_everywhere():
    import driver.session
    import fixtures.device
    import fixtures.emulator
    import service.commands._args
    import service.config

    assert messages.BAUD_RATES == (9600, 19200, 38400, 500000)
    for module in (driver, driver.session, fixtures.device, fixtures.emulator, service.config,
                   service.commands._args):
        assert module.BAUD_RATES is messages.BAUD_RATES, module.__name__


def test_the_method_names_are_mappings_everywhere():
    import service.benchmark.synthetic
    import service.commands.bench
    import service.config

    assert mapping.METHODS == ("wsac", "smsm", "iepf")
    for module in (service.config, service.commands.bench, service.benchmark.synthetic):
        assert module.METHODS is mapping.METHODS, module.__name__
    assert [mapping.params_class(m).__name__ for m in mapping.METHODS] == [
        "WSACParams", "SMSMParams", "IEPFParams"]
    with pytest.raises(ValueError, match="wsac, smsm, iepf; got 'ransac'"):
        mapping.params_class("ransac")


def test_the_wsac_kernel_breaks_where_the_breakpoint_detector_does():
    # The kernel inlines max_jump (numba compiles only the kernel's own functions): the same
    # breakpoints on pairs near the threshold, at the detector's default angle.
    assert _wsac_kernel.LAMBDA_ANGLE == LAMBDA_ANGLE == BreakpointParams().lambda_angle
    rng = np.random.default_rng(7)
    sigma = 0.03
    params = BreakpointParams(sigma_r=sigma)
    n = 4000
    r0 = rng.uniform(0.2, 30.0, n)
    dphi = rng.uniform(0.0, 1.2 * LAMBDA_ANGLE, n)
    # the second reading's range spread around the largest jump the detector allows
    jump = np.where(dphi < LAMBDA_ANGLE, max_jump(r0, np.minimum(dphi, 0.99 * LAMBDA_ANGLE),
                                                  LAMBDA_ANGLE, sigma), 1.0)
    r1 = r0 + rng.uniform(-1.5, 1.5, n) * jump
    r1 = np.abs(r1) + 0.01
    phi0 = rng.uniform(0.0, math.pi - 0.2, n)
    agree = 0
    for i in range(n):
        rho = np.array([r0[i], r1[i]])
        phi = np.array([phi0[i], phi0[i] + dphi[i]])
        x, y = rho * np.cos(phi), rho * np.sin(phi)
        detector = bool(adaptive_breakpoints(rho, phi, params)[1])
        kernel = bool(_wsac_kernel._breaks(x, y, rho, phi, 0, 1, 3.0 * sigma))
        agree += detector == kernel
    assert agree == n
    with np.errstate(divide="ignore"):
        assert max_jump(2.0, 0.0, LAMBDA_ANGLE, sigma) == pytest.approx(3 * sigma)


@pytest.mark.parametrize("package", [driver, mapping, fixtures])
def test_a_package_exports_what_it_lists(package):
    names = package.__all__
    assert len(names) == len(set(names))
    for name in names:
        assert getattr(package, name) is not None, name


def test_the_driver_surface_is_small_and_the_codec_loads_no_pyserial():
    assert len(driver.__all__) <= 30
    assert {"LMS2xx", "Scan", "Variant", "Units", "MeasuringMode", "Reason", "DriverError",
            "ConfigError", "TelegramDecoder", "parse_reply"} <= set(driver.__all__)
    code = ("import sys, driver; from driver import TelegramDecoder, parse_reply, Scan; "
            "assert 'serial' not in sys.modules; from driver import LMS2xx; "
            "assert 'serial' in sys.modules; print('ok')")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.stdout.strip() == "ok", done.stderr
