"""``scanlines bench --sweep METHOD.FIELD=V1,V2``: one method run once per value of one
parameter (the sweeps that chose the defaults)."""

from __future__ import annotations

import dataclasses

from service.benchmark.report import SUMMARY_HEAD, summary_row
from service.benchmark.synthetic import (
    METHODS,
    BenchConfig,
    BenchResult,
    default_params,
    get_path,
    replace_path,
    run_benchmark,
    sensor_params,
)

# --------------------------------------------------------------------------- sweeps

def sweep_example(method: str = "wsac") -> str:
    """A valid ``--sweep`` value for ``method`` from its first float parameter other than the
    noise ``sigma`` (which the sensor's noise sets): its default and 1.25 times it."""
    params = default_params(method)
    name, value = next((f.name, getattr(params, f.name)) for f in dataclasses.fields(params)
                       if f.init and f.name != "sigma" and type(getattr(params, f.name)) is float)
    return f"{method}.{name}={value:g},{value * 1.25:g}"


def parse_sweep(spec: str) -> tuple[str, str, list]:
    """``"wsac.t_sigma=2.5,3,3.5"`` -> ("wsac", "t_sigma", [2.5, 3.0, 3.5]).

    The field may be dotted into nested dataclasses (``smsm.breakpoints.sigma_r=...``).
    Values are converted to the type of the field's default. Raises ValueError naming the
    accepted methods and fields.
    """
    if "=" not in spec or "." not in spec.split("=", 1)[0]:
        raise ValueError(f"--sweep expects METHOD.FIELD=V1,V2,... (e.g. {sweep_example()}), got {spec!r}")
    key, values = spec.split("=", 1)
    method, path = key.split(".", 1)
    if method not in METHODS:
        raise ValueError(f"--sweep: unknown method {method!r}; accepted: {', '.join(METHODS)}")
    default = default_params(method)
    current = get_path(default, path, method)
    out = []
    for text in values.split(","):
        text = text.strip()
        try:
            if isinstance(current, bool):
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError
                out.append(text.lower() in ("true", "1"))
            elif isinstance(current, int):
                out.append(int(text))
            elif current is None or isinstance(current, float):
                out.append(None if text.lower() == "none" else float(text))
            else:
                out.append(type(current)(text))
        except ValueError:
            raise ValueError(f"--sweep {key}: cannot read {text!r} as {type(current).__name__}") from None
    if not out:
        raise ValueError(f"--sweep {key}: no values")
    return method, path, out


def run_sweep(config: BenchConfig, spec: str, progress: bool = True,
              baseline: str | None = "smsm") -> tuple[list[BenchResult], str]:
    """Run one method once per value of one parameter; returns the runs and a Markdown table."""
    method, path, values = parse_sweep(spec)
    default = sensor_params(method, config.sigma)
    runs = []
    for v in values:
        params = replace_path(default, path, v)
        methods = {method: params}
        if baseline and baseline != method:
            methods[baseline] = None
        runs.append(run_benchmark(config, methods, progress, label=f"{method}.{path}={v}"))
    rows = [f"## Sweep {method}.{path} (default {get_path(default, path, method)}), "
            f"{config.scans} scans, sigma {config.sigma * 100:g} cm, spurious {config.spurious * 100:g} %",
            "", SUMMARY_HEAD, "|" + "|".join(["---"] * 14) + "|"]
    for run in runs:
        rows.append(summary_row(run.label, run.methods[method]))
    return runs, "\n".join(rows)


