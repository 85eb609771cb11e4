"""The demo's live view (service.cli.live_view): log records through its console."""

from __future__ import annotations

import io
import logging

from rich.console import Console
from rich.live import Live
from rich.text import Text

from service.cli.live_view import logs_through


def test_log_records_go_through_the_live_views_console():
    """While the view owns the terminal, a log record is printed by the view's console
    (above the panel, which rich redraws whole: one intact copy in the output), not
    written by the stderr handler into the middle of the frame; the root logger's
    handlers come back afterwards."""
    out = io.StringIO()
    console = Console(file=out, force_terminal=True, width=80)
    root = logging.getLogger()
    saved = root.handlers[:]
    stray = io.StringIO()
    root.addHandler(logging.StreamHandler(stray))
    before = root.handlers[:]
    try:
        with logs_through(console), Live(Text("PANEL"), console=console, auto_refresh=False):
            logging.getLogger("service.test").warning("a line for the log")
        assert root.handlers == before
        assert "a line for the log" in out.getvalue()
        assert stray.getvalue() == ""  # not through the plain handler
    finally:
        root.handlers = saved
