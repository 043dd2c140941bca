"""railcal's error tree.

Every failure railcal raises on purpose is a :class:`RailcalError`. Each subclass also derives
from the builtin it refines, so callers may catch either (``except ValueError`` still works).
"""

from __future__ import annotations


class RailcalError(Exception):
    """Root of railcal's own errors."""


class ModelInputError(RailcalError, ValueError):
    """A numerics input is physically impossible or outside the model's validity.

    :ivar quantity: name of the offending quantity (e.g. ``"p_i"``), so diagnostics can count it.
    :ivar value: the value that was rejected (a tuple when a pair is rejected together).
    """

    def __init__(self, quantity: str, value: float | tuple[float, ...], reason: str) -> None:
        self.quantity = quantity
        self.value = value
        self.reason = reason
        super().__init__(f"{quantity} = {value!r}: {reason}")


class ConfigError(RailcalError, ValueError):
    """A configuration or scenario file is invalid; the message names the key and the reason."""


class SignalError(RailcalError, ValueError):
    """A bus signal is missing, undecodable or implausible."""


class RecordingError(RailcalError, ValueError):
    """A recording cannot support the analysis asked of it (too short, no excitation, bad columns)."""


class BusError(RailcalError, OSError):
    """The CAN bus could not be opened or used."""


class StateError(RailcalError, OSError):
    """Persisted learning state could not be read or written."""
