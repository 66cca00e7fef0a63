"""Progress bars for long jobs (tqdm on stderr; off when stderr is not a terminal or TACTFUL_PROGRESS=0)."""

from __future__ import annotations

import os
import sys

from tqdm import tqdm


def progress(total: int | None = None, desc: str = "", unit: str = "it"):
    disable = os.environ.get("TACTFUL_PROGRESS", "") == "0" or not sys.stderr.isatty()
    return tqdm(total=total, desc=desc, unit=unit, disable=disable, dynamic_ncols=True, leave=False)
