"""Typed errors of bjot. Every error a user can cause derives from `BjotError`.

The CLI turns a `BjotError` into one clear line on stderr and exit code 2, never a traceback.
"""

from __future__ import annotations


class BjotError(Exception):
    """An error caused by user input or the environment (bad config, map, unreachable router)."""


class ConfigError(BjotError, ValueError):
    """The mission config (TOML or --set override) is invalid."""


class MapError(BjotError, ValueError):
    """A map file is missing, unreadable or not a valid grid."""


class InfeasibleError(BjotError, ValueError):
    """A problem cannot be solved as given (e.g. a victim unreachable with full energy)."""


class TransportError(BjotError):
    """The Zenoh transport could not be opened or used (e.g. unreachable router)."""
