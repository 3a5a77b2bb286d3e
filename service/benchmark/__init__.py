"""The line-extraction benchmark behind ``scanlines bench`` (not part of the library).

It sits above ``mapping`` (the methods it measures) and ``fixtures.world`` (the simulated
worlds and their ground truth), so ``mapping`` stays free of both. Pure computation is
apart from its presentation:

- :mod:`service.benchmark.synthetic`: the WSAC paper's experiment (simulated scans,
  matching lines to walls, per-wall tallies, Cramer-Rao bounds, the quality bars).
- :mod:`service.benchmark.furnished`: the furnished-rooms condition (rays through segments).
- :mod:`service.benchmark.real_logs`: the PLE protocol's ray-cast evaluation of real logs.
- :mod:`service.benchmark.tracking`: the line map's section (track identity per wall and
  motion on the synthetic path, relative pose error and map consistency on real logs).
- :mod:`service.benchmark.sweep`: one method run once per value of one parameter.
- :mod:`service.benchmark.report`: the Markdown tables of all of the above.
- :mod:`service.benchmark.plots`: the PNG figures (matplotlib, imported when drawing).
- :mod:`service.benchmark.progress`: the progress bar (tqdm, imported when a run starts).
"""
