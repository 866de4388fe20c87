"""Input errors: one exception type for everything a user can get wrong.

Files and command-line arguments are checked once, where they enter the
package (input is checked once, where it enters). Every problem becomes an :class:`InputError` that
names the file, the key and the offending value, so that the command line
can print it as one line and exit with status 2.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable
from pathlib import Path
from typing import Any

__all__ = ["InputError", "did_you_mean", "shorten"]


class InputError(ValueError):
    """A bad file or argument given by the user.

    Parameters
    ----------
    message : str
        What is wrong, in a few words ("must be positive").
    file : str or Path, optional
        The file the value came from (or ``"<argument>"``).
    key : str, optional
        Dotted key of the value inside the file (``"leg[2].link_length"``).
    value : Any, optional
        The offending value, shown with ``repr``.
    """

    NO_VALUE = object()

    def __init__(
        self,
        message: str,
        *,
        file: str | Path | None = None,
        key: str | None = None,
        value: Any = NO_VALUE,
    ) -> None:
        self.message = message
        self.file = None if file is None else str(file)
        self.key = key
        self.value = value
        super().__init__(self.one_line())

    def __reduce__(self):
        # picklable with its parts (a run's figures are drawn in a child process that
        # sends its error back), the "no value" sentinel kept as itself
        value = _NoValue if self.value is InputError.NO_VALUE else self.value
        state = {k: v for k, v in self.__dict__.items() if k != "value"}
        return (_rebuild_input_error, (type(self), self.message, self.file, self.key, value),
                state)

    def one_line(self) -> str:
        """The error as one line: ``FILE: key 'K': MESSAGE (got VALUE)``."""
        parts = []
        if self.file is not None:
            parts.append(f"{self.file}:")
        if self.key is not None:
            parts.append(f"key '{self.key}':")
        parts.append(self.message)
        text = " ".join(parts)
        if self.value is not InputError.NO_VALUE:
            text += f" (got {shorten(repr(self.value))})"
        return " ".join(text.splitlines())


class _NoValue:
    """Stands for :attr:`InputError.NO_VALUE` in a pickle (a class pickles by name)."""


def _rebuild_input_error(cls, message, file, key, value):
    err = cls.__new__(cls)
    InputError.__init__(err, message, file=file, key=key,
                        value=InputError.NO_VALUE if value is _NoValue else value)
    return err


def shorten(text: str, limit: int = 80) -> str:
    """``text`` cut in the middle to at most ``limit`` characters.

    The start and the end are kept, so that a long path still shows its file
    name (``'/a/very/long/.../mach.toml'``).
    """
    if len(text) <= limit:
        return text
    head = (limit - 3) // 2
    tail = limit - 3 - head
    return text[:head] + "..." + text[-tail:]


def did_you_mean(word: str, choices: Iterable[str]) -> str:
    """A ``"; did you mean 'x'?"`` suffix when a close match exists, else ``""``."""
    close = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return f"; did you mean '{close[0]}'?" if close else ""
