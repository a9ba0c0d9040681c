"""The project's error hierarchy, in one place.

Boundaries (command line, configuration files, wire messages, hardware) raise these, never
``assert``; callers catch :class:`VisflockError` to report a one-line message.
"""

from __future__ import annotations


class VisflockError(Exception):
    """Base of every error visflock raises on purpose."""


class ConfigError(VisflockError, ValueError):
    """A configuration value or key is invalid; the message names the key and the value."""


class InputError(VisflockError, ValueError):
    """An argument to a public function is malformed (shape, NaN, range); the message names it."""


class ProtocolError(VisflockError):
    """A wire message could not be decoded or failed validation."""


class HardwareError(VisflockError):
    """A camera, Bluetooth adapter or robot is missing, refused or stopped answering."""


class DeadlineError(VisflockError, TimeoutError):
    """A wait ran past its deadline."""
