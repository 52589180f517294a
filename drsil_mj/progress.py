"""Progress bars for the long stages (rollouts, training, rendering): tqdm's, shown where someone watches.

On a terminal and in a notebook (tqdm.auto picks its widget there) the bar is drawn as usual. When
standard error goes to a file or a pipe (a log, CI), no bar is drawn: a bar's carriage-return
updates would fill the log, and the stage lines that the commands print say where a run is.
"""

from __future__ import annotations

import sys
from typing import Any, Iterable, Optional

__all__ = ["progress_bar"]


def _watched() -> bool:
    import tqdm.autonotebook
    import tqdm.std

    if tqdm.autonotebook.tqdm is not tqdm.std.tqdm:  # an IPython kernel: tqdm.auto draws a widget
        return True
    isatty = getattr(sys.stderr, "isatty", None)
    return bool(isatty is not None and isatty())


def progress_bar(iterable: Optional[Iterable[Any]] = None, **kwargs: Any) -> Any:
    """``tqdm.auto.tqdm(iterable, **kwargs)``, disabled unless a terminal or a notebook shows it."""
    from tqdm.auto import tqdm

    kwargs.setdefault("disable", not _watched())
    return tqdm(iterable, **kwargs)
