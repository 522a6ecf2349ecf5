"""Exceptions raised by erakit.

Every error erakit raises on purpose derives from :class:`ErakitError`, so a
caller can catch the library's own failures without catching programming
errors. The hierarchy::

    ErakitError
    ├── DataError           bad or unusable measurement data (CSV, arrays)
    │   └── ExcitationError the data does not excite the system as required
    ├── RealizationError    ERA cannot produce a model from these Markov parameters
    ├── ModelError          invalid model, or an operation the model does not allow
    │   └── ModelFileError  a model file that does not follow ``erakit-model/1``
    └── ParameterError      an option with an invalid value (also a ``ValueError``)

Messages name the problem and, where one exists, the fix.
"""

from __future__ import annotations

__all__ = [
    "DataError",
    "ErakitError",
    "ExcitationError",
    "ModelError",
    "ModelFileError",
    "ParameterError",
    "RealizationError",
]


class ErakitError(Exception):
    """Base class of every error erakit raises deliberately."""


class DataError(ErakitError):
    """Measurement data that cannot be used as given."""


class ExcitationError(DataError):
    """The inputs do not excite the system the way the chosen method needs."""


class RealizationError(ErakitError):
    """ERA could not realize a model from the Markov parameters."""


class ModelError(ErakitError):
    """An invalid model, or an operation the model does not support."""


class ModelFileError(ModelError):
    """A model file that does not follow the ``erakit-model/1`` schema."""


class ParameterError(ErakitError, ValueError):
    """An option with a value outside what is allowed."""
