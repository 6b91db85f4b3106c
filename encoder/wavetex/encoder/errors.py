"""Errors raised by wavetex.

Every error a user can cause derives from :class:`WavetexError` and from the
builtin it most resembles, so callers can catch either::

    WavetexError
     ├── InputError(ValueError)        unreadable, unsupported or invalid input data / options
     │    └── NonFiniteError            NaN or Inf in the input
     ├── TargetError(ValueError)       an impossible compression target
     ├── ContainerError(ValueError)    a .wct file that is truncated, corrupt or of unknown version
     │    └── UnsupportedVersion        a .wct format version this build does not read
     └── MemoryLimitError(MemoryError) work that would need more memory than allowed, refused
                                        before it starts (a decode of a huge declared shape)

The CLI prints ``str(error)`` on one line and exits with status 2.
"""

from __future__ import annotations


class WavetexError(Exception):
    """Base class of every error wavetex raises on purpose."""


class InputError(WavetexError, ValueError):
    """The input file or array cannot be read or is not valid for encoding."""


class NonFiniteError(InputError):
    """The input holds NaN or Inf values."""


class TargetError(WavetexError, ValueError):
    """A compression target that cannot be met (e.g. a ratio below what the format allows)."""


class ContainerError(WavetexError, ValueError):
    """A .wct container that is truncated, corrupt, or otherwise not readable."""


class UnsupportedVersion(ContainerError):
    """A .wct container written in a format version this build does not read."""


class MemoryLimitError(WavetexError, MemoryError):
    """Work whose memory need, known before it starts, exceeds the allowed bound."""


__all__ = [
    "ContainerError",
    "InputError",
    "MemoryLimitError",
    "NonFiniteError",
    "TargetError",
    "UnsupportedVersion",
    "WavetexError",
]
