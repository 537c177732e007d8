"""What the command-line tools print, and what they keep off the console.

``say(text)`` prints a line (stderr by default) and logs it to the ``rockrl`` logger, so the run's log file
(Hydra's ``<run dir>/<tool>.log``: ``conf/hydra/job_logging/rockrl.yaml``, a file-only handler) holds what the
console showed, progress bar aside. ``quiet_libraries()`` keeps library log lines out of the progress bar."""

from __future__ import annotations

import logging
import sys

log = logging.getLogger("rockrl")


def say(text: str = "", file=None) -> None:
    """Print ``text`` (to ``file``, stderr by default) and log it (INFO) for the run's log file."""
    print(text, file=file if file is not None else sys.stderr, flush=True)
    log.info(text)


def quiet_libraries() -> None:
    """TorchRL's console logger (INFO, coloured, on stdout) to WARNING, and matplotlib's headless backend (Agg, so a
    plot never needs a display). Called by the entry points before they build anything."""
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    logging.getLogger("matplotlib").setLevel(logging.ERROR)  # e.g. "Matplotlib is building the font cache" (a warning)
    import matplotlib

    matplotlib.use("Agg")
