"""The line map's kernels compiled: `mapping._linemap_kernel`'s functions through numba.

As `mapping._wsac_numba`: each function is compiled from its own code object with the
kernel module's globals, the other kernel functions resolving to their compiled versions;
``cache=True`` keeps the machine code on disk (``NUMBA_CACHE_DIR`` or ``mapping/__pycache__``).
The first call of each compiles it (a few seconds) or loads it from the cache.
"""

from __future__ import annotations

import types

from numba import njit

from mapping import _linemap_kernel

__all__ = ["KERNELS", "assign_dense", "line_d2", "merge_rows", "associate", "lines_agree", "seen_apart", "bookkeep",
           "carve", "end_boxes", "first_at_least", "fuse", "gate_pairs", "merge_pairs", "predict", "subtract", "add_pose_term", "merge_candidates",
           "mapped_lines", "widened", "extend", "carve_map", "grow", "compact", "copied", "trig", "compact_trig",
           "hull_of", "extent_hulls", "gathered", "bounds_pass", "near_rows", "one_circle", "hull_circles", "segments_circle", "update_map"]

KERNELS = tuple(name for name, value in vars(_linemap_kernel).items()
                if isinstance(value, types.FunctionType) and value.__module__ == _linemap_kernel.__name__)

_namespace = dict(vars(_linemap_kernel))
for _name in KERNELS:
    _py = getattr(_linemap_kernel, _name)
    _copy = types.FunctionType(_py.__code__, _namespace, _name, _py.__defaults__)
    _copy.__qualname__, _copy.__doc__ = _py.__qualname__, _py.__doc__
    _namespace[_name] = njit(cache=True)(_copy)

gate_pairs = _namespace["gate_pairs"]
fuse = _namespace["fuse"]
carve = _namespace["carve"]
end_boxes = _namespace["end_boxes"]
first_at_least = _namespace["first_at_least"]
subtract = _namespace["subtract"]
merge_pairs = _namespace["merge_pairs"]
predict = _namespace["predict"]
assign_dense = _namespace["assign_dense"]
associate = _namespace["associate"]
lines_agree = _namespace["lines_agree"]
line_d2 = _namespace["line_d2"]
seen_apart = _namespace["seen_apart"]
bookkeep = _namespace["bookkeep"]
merge_rows = _namespace["merge_rows"]
add_pose_term = _namespace["add_pose_term"]
merge_candidates = _namespace["merge_candidates"]
mapped_lines = _namespace["mapped_lines"]
widened = _namespace["widened"]
extend = _namespace["extend"]
carve_map = _namespace["carve_map"]
grow = _namespace["grow"]
compact = _namespace["compact"]
copied = _namespace["copied"]
trig = _namespace["trig"]
compact_trig = _namespace["compact_trig"]
hull_of = _namespace["hull_of"]
extent_hulls = _namespace["extent_hulls"]
gathered = _namespace["gathered"]
bounds_pass = _namespace["bounds_pass"]
near_rows = _namespace["near_rows"]
one_circle = _namespace["one_circle"]
hull_circles = _namespace["hull_circles"]
segments_circle = _namespace["segments_circle"]
update_map = _namespace["update_map"]
