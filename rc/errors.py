"""Errors raised by :mod:`rc` for input it cannot accept.

``rc`` is pure numerics and does not depend on the bench's exception hierarchy
(:mod:`drivers.errors`); its errors are :class:`ValueError` subclasses that name the offending
field, the value given and what would have been accepted, so the ``hil`` command can turn them into
a one-paragraph message (exit code 2).
"""

from __future__ import annotations

from typing import Any


class RCParameterError(ValueError):
    """A parameter ``rc`` cannot work with (impossible profile, bad design parameter, preview too
    long for the period, ...).

    Parameters
    ----------
    field
        Name of the parameter or file field concerned, e.g. ``"ipap"`` or ``"period_samples"``.
    value
        The value that was given.
    accepted
        What would have been accepted, in words (a range, a list of names, a format).
    reason
        Optional extra explanation of why the value is refused.

    Attributes
    ----------
    field, value, accepted, reason
        As given, so callers can build their own message.
    """

    def __init__(self, field: str, value: Any, accepted: str, reason: str = ""):
        self.field = field
        self.value = value
        self.accepted = accepted
        self.reason = reason
        super().__init__(self._message())

    def _message(self) -> str:
        text = f"{self.field} = {self.value!r} is not accepted"
        if self.reason:
            text += f": {self.reason}"
        return f"{text} (accepted: {self.accepted})"


class DesignFileError(RCParameterError):
    """A design file that cannot be loaded: another format version, corrupted, a missing or
    malformed field.

    Parameters
    ----------
    path
        The design file.
    field
        The field concerned (``"format_version"``, ``"checksum"``, ``"model.a"``, ``"<json>"`` for a
        file that is not JSON at all).
    value, accepted, reason
        As for :class:`RCParameterError`.
    """

    def __init__(self, path: str, field: str, value: Any, accepted: str, reason: str = ""):
        self.path = str(path)
        super().__init__(field, value, accepted, reason)

    def _message(self) -> str:
        return f"{self.path}: {super()._message()}"
