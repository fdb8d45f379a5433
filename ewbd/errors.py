"""Error types. The CLI turns each into a one-line message and a documented exit status.

Exit statuses (documented in the README):
    0  success (`ewbd run`: the programme ran to its end, --duration elapsed, or SIGINT/SIGTERM)
    1  the run ended in a fault (safe state reached); `ewbd simulate`: the model plant self-locked
    2  bad input: configuration, profile, path, design that self-locks, missing CAN interface
    3  runtime failure outside the loop (backend lost, writer failed)
    4  `ewbd run` never armed: its programme never ran (the driver refused, or the loop was not on time)
"""
from __future__ import annotations


class EwbdError(Exception):
    """Base of every error the CLI reports as one line."""

    exit_code: int = 3


class ConfigError(EwbdError):
    """A configuration key, value or file is not acceptable."""

    exit_code = 2


class SelfLockingError(ConfigError):
    """tan(alpha) <= mu: the wedge would self-lock."""


class ProfileError(EwbdError):
    """A setpoint profile is malformed."""

    exit_code = 2


class LogPathError(EwbdError):
    """The log file cannot be written."""

    exit_code = 2


class InterfaceError(EwbdError):
    """A CAN interface is missing or down."""

    exit_code = 2


class TuningInfeasible(EwbdError):
    """`ewbd tune`: the constraints cannot be met within the bounds (the message gives the best found)."""

    exit_code = 2


class RunFaulted(EwbdError):
    """The run ended in the safe state because of a fault."""

    exit_code = 1


class NeverArmed(EwbdError):
    """`ewbd run` ended without arming: the programme never ran (the message says why and what to change)."""

    exit_code = 4
