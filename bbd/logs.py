"""Log lines as journald wants them: ``<prio>logger: message``, one line per
record. Used by the daemon and by the e-stop guardian process.

Example::

    from bbd.logs import setup_logging
    setup_logging("info")
    logging.getLogger("bbd").warning("bus arm degraded")  # "<4>bbd: bus arm degraded"
"""

from __future__ import annotations

import logging
import os
import sys

_PRIORITY = ((logging.CRITICAL, 2), (logging.ERROR, 3), (logging.WARNING, 4), (logging.INFO, 6))


def syslog_priority(levelno: int) -> int:
    """The syslog priority journald stores for a Python log level (WARNING -> 4)."""
    for threshold, prio in _PRIORITY:
        if levelno >= threshold:
            return prio
    return 7


class OneLineFormatter(logging.Formatter):
    """``<prio>logger: message``, one line per record, so journald keeps the
    level of every event and a traceback stays one entry (its lines joined
    with `` | ``).

    Example::

        handler.setFormatter(OneLineFormatter())
        log.warning("bus arm degraded")      # "<4>bbd.hardware: bus arm degraded"
    """

    def __init__(self, timestamps: bool = False) -> None:
        fmt = "%(asctime)s %(name)s: %(message)s" if timestamps else "%(name)s: %(message)s"
        super().__init__(fmt)

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        return f"<{syslog_priority(record.levelno)}>" + " | ".join(
            line for line in text.splitlines() if line.strip()
        )


def setup_logging(level: str = "info") -> logging.Handler:
    """One stderr handler on the root logger with `OneLineFormatter`."""
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, "_bbd", False):
            root.removeHandler(h)
    handler = logging.StreamHandler(sys.stderr)
    handler._bbd = True  # type: ignore[attr-defined]
    # journald timestamps each line itself; elsewhere the time helps
    handler.setFormatter(OneLineFormatter(timestamps="JOURNAL_STREAM" not in os.environ
                                          and sys.stderr.isatty()))
    root.addHandler(handler)
    set_log_level(level)
    return handler


def set_log_level(level: str) -> None:
    value = logging.getLevelName(level.upper())
    if not isinstance(value, int):
        raise ValueError(f"unknown log level {level!r}; expected debug, info, warning, error")
    logging.getLogger().setLevel(value)
