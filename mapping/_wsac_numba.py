"""WSAC's kernel compiled: `mapping._wsac_kernel`'s functions, the same source, through numba.

Each kernel function is compiled from its own code object with the kernel module's globals,
except that the names of the other kernel functions resolve to their compiled versions, so
a compiled function calls compiled functions. numba keeps the machine code in its on-disk
cache (``cache=True``: ``NUMBA_CACHE_DIR`` if set, else ``mapping/__pycache__``), keyed by
the kernel's source file, so editing `mapping._wsac_kernel` recompiles on the next call.

Importing this module needs numba but compiles nothing: the first call of an entry point
compiles it (15-40 s on a 2-core machine) or loads it from the cache.
"""

from __future__ import annotations

import types

from numba import njit

from mapping import _wsac_kernel

__all__ = ["valid_readings", "wsac_kernel", "KERNELS"]

#: The kernel module's functions, all compiled (helpers included: numba calls them compiled).
KERNELS = tuple(name for name, value in vars(_wsac_kernel).items()
                if isinstance(value, types.FunctionType) and value.__module__ == _wsac_kernel.__name__)

_namespace = dict(vars(_wsac_kernel))
for _name in KERNELS:
    _py = getattr(_wsac_kernel, _name)
    _copy = types.FunctionType(_py.__code__, _namespace, _name, _py.__defaults__)
    _copy.__qualname__, _copy.__doc__ = _py.__qualname__, _py.__doc__
    _namespace[_name] = njit(cache=True)(_copy)

valid_readings = _namespace["valid_readings"]
wsac_kernel = _namespace["wsac_kernel"]
