"""The benchmark's progress bar on stderr (tqdm, imported only when a run starts)."""

from __future__ import annotations


def progress_bar(total: int, desc: str, enabled: bool):
    import sys

    from tqdm import tqdm

    return tqdm(total=total, desc=desc, file=sys.stderr, disable=not enabled, leave=False,
                dynamic_ncols=True)


