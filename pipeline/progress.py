"""How long-running work reports progress, without knowing who listens (no I/O here).

A stage calls ``say(message)`` when it enters a phase, and ``say(phase, done=n, total=m)``
as it counts through one: the same ``phase`` text with growing ``done`` is one bar to a
renderer (the CLI draws it with rich on a terminal).  ``finished=True`` marks a line that a
renderer keeps once the work moves on (``bb run``'s finished stages and their times).
"""

from __future__ import annotations

from typing import Protocol


class Progress(Protocol):
    def __call__(self, message: str, *, done: int | None = None, total: int | None = None,
                 finished: bool = False) -> None: ...


def silent(message: str, *, done: int | None = None, total: int | None = None,
           finished: bool = False) -> None:
    """The listener of work nobody watches."""


def tagged(say: Progress, prefix: str) -> Progress:
    """``say`` with ``prefix`` before every message (``bb run``'s "[2/5 plan]")."""
    def tell(message: str, *, done: int | None = None, total: int | None = None,
             finished: bool = False) -> None:
        say(f"{prefix} {message}", done=done, total=total, finished=finished)
    return tell
