"""The terminal's view of :mod:`pipeline.progress`: a rich progress bar on stderr.

A phase that counts (``done``/``total``) is a bar with ``done/total``, the time spent and an
estimate of the time left; a phase that does not is a spinner with its message.  Lines
marked ``finished`` (``bb run``'s stages, with their times) stay on the screen.  Nothing is
drawn when stderr is not a terminal or under ``--json``, so logs and pipes stay clean.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    SpinnerColumn,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.text import Text

from pipeline.progress import Progress as Listener
from pipeline.progress import silent


class _Left(ProgressColumn):
    """"≈ 0:01:05 left" for a phase that counts, nothing for one that does not (a spinner
    has no estimate to give)."""

    def __init__(self) -> None:
        super().__init__()
        self.remaining = TimeRemainingColumn()

    def render(self, task) -> Text:
        if task.total is None:
            return Text("")
        shown = self.remaining.render(task)
        return Text.assemble("≈ ", shown, " left", style=shown.style)


class _Counts(MofNCompleteColumn):
    def render(self, task) -> Text:
        return Text("") if task.total is None else super().render(task)


class _Bar:
    """One rich task, reset whenever a new phase starts: a message without counts, a new
    ``total``, or a count that goes back (each phase's estimate starts afresh)."""

    def __init__(self, progress: Progress) -> None:
        self.progress = progress
        self.task: TaskID = progress.add_task("working…", total=None)
        self.phase: tuple[int | None, int] | None = None

    def __call__(self, message: str, *, done: int | None = None, total: int | None = None,
                 finished: bool = False) -> None:
        text = escape(message)
        if finished:
            self.progress.console.print(f"  [green]✓[/] {text}", highlight=False)
            return
        if done is None or total is None:
            self.progress.reset(self.task, total=None, completed=0, description=text)
            self.phase = None
            return
        if self.phase is None or self.phase[0] != total or done < self.phase[1]:
            self.progress.reset(self.task, total=total, completed=done, description=text)
        else:
            self.progress.update(self.task, completed=done, description=text)
        self.phase = (total, done)


@contextmanager
def progress_bar(enabled: bool, console: Console) -> Iterator[Listener]:
    """A listener that draws on ``console`` while the block runs (transient: the bar goes
    when the work is done; the finished lines stay)."""
    if not enabled or not console.is_terminal:
        yield silent
        return
    columns = (SpinnerColumn(), TextColumn("{task.description}"), BarColumn(), _Counts(),
               TimeElapsedColumn(), TextColumn("elapsed"), _Left())
    with Progress(*columns, console=console, transient=True) as progress:
        yield _Bar(progress)
