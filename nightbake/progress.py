"""Messages and progress bars on stderr (rich); silent with ``--quiet``."""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable, Iterator

from rich.console import Console
from rich.markup import escape
from rich.progress import (BarColumn, MofNCompleteColumn, Progress, ProgressColumn, TextColumn, TimeElapsedColumn,
                           TimeRemainingColumn)
from rich.text import Text

from nightbake.errors import NightbakeWarning


def say_warnings(console: Console) -> None:
    """From now on, a NightbakeWarning prints on ``console`` as "warning: …", without the source line (it
    concerns the result, not the code); any other warning as Python shows it."""
    show = warnings.showwarning
    warnings.showwarning = lambda message, category, *rest: (
        console.print(f"[yellow]warning:[/yellow] {escape(str(message))}", soft_wrap=True)
        if issubclass(category, NightbakeWarning) else show(message, category, *rest))


@contextlib.contextmanager
def warnings_said(console: Console) -> Iterator[None]:
    """Within it, warnings are said as :func:`say_warnings` says them."""
    with warnings.catch_warnings():
        say_warnings(console)
        yield


class RateColumn(ProgressColumn):
    """Items per second (lamps, rows), once rich has measured it."""

    def render(self, task) -> Text:
        return Text(f"{task.speed:.1f}/s" if task.speed else "", style="progress.data.speed")


class Reporter:
    def __init__(self, quiet: bool = False):
        self.quiet = quiet
        self.console = Console(stderr=True, highlight=False)

    def info(self, message: str) -> None:
        if not self.quiet:
            self.console.print(message)

    def warn(self, message: str) -> None:
        # warnings show even with --quiet: they concern the result
        self.console.print(f"[yellow]warning:[/yellow] {message}")

    @contextlib.contextmanager
    def bar(self, description: str, total: float) -> Iterator[Callable[[float, float | None], None]]:
        """Yield ``update(done, total=None)``; draws a bar unless quiet or not a terminal."""
        if self.quiet or not self.console.is_terminal:
            yield lambda done, total=None: None
            return
        columns = (TextColumn("  {task.description}"), BarColumn(), MofNCompleteColumn(), RateColumn(),
                   TimeElapsedColumn(), TimeRemainingColumn())
        with Progress(*columns, console=self.console, transient=True) as progress:
            task = progress.add_task(description, total=total)

            def update(done: float, new_total: float | None = None) -> None:
                progress.update(task, completed=done, total=new_total if new_total is not None else total)

            yield update
