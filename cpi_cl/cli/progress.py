"""Progress display on stderr (tqdm), silent when ``--quiet`` or ``--json`` is given."""

from __future__ import annotations

import sys
from collections.abc import Callable


def plane_progress(total: int, *, enabled: bool, desc: str = "planes") -> tuple[Callable, Callable]:
    """``(update(done, total), close())`` for a bar counting planes."""
    if not enabled:
        return (lambda done, total: None), (lambda: None)
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="plane", file=sys.stderr, leave=False)

    def update(done: int, _total: int) -> None:
        bar.update(done - bar.n)

    return update, bar.close
