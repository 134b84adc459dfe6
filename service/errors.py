"""The one error tree of xymount.

Every error the project raises on purpose is a subclass of :class:`XymountError`, so a caller
can catch the project's errors without catching programming mistakes.  This module imports
nothing, so every layer (numerics, drivers, simulator, service) may use it; it is the only
module of ``service`` that ``drivers`` and ``simulator`` import.
"""

from __future__ import annotations


class XymountError(Exception):
    """Root of every error raised by xymount."""

    def __reduce__(self):
        # Pickled whole, whatever the subclass's constructor takes: an error raised in an
        # analysis worker process reaches the API process as the same class with the same
        # message and attributes (pickle's default would call the constructor with the message
        # alone, which fails for the errors that take more).
        return _rebuild_error, (type(self), self.args, dict(self.__dict__))


def _rebuild_error(cls, args, state):
    error = cls.__new__(cls, *args)
    Exception.__init__(error, *args)
    error.__dict__.update(state)
    return error


# --- input and data -------------------------------------------------------------------------
class InputError(XymountError, ValueError):
    """Bad input from a user: a malformed file, an out-of-range value, an unknown option."""


class ObservationFileError(InputError):
    """A pointing-observation file could not be read.

    The message always names the file, the line and what was wrong.
    """

    def __init__(self, path: str, line: int | None, problem: str) -> None:
        self.path = str(path)
        self.line = line
        self.problem = problem
        where = f"{self.path}, line {line}" if line is not None else self.path
        super().__init__(f"{where}: {problem}")


class ModelFileError(InputError):
    """A pointing-model file could not be read or is inconsistent."""


class UnknownTermError(InputError):
    """A pointing-term code that the catalogue does not know."""


# --- fitting --------------------------------------------------------------------------------
class FitError(XymountError):
    """A fit could not be made."""


class RankDeficientError(FitError):
    """The chosen terms cannot be told apart on these points (the design matrix is singular)."""

    def __init__(self, message: str, terms: list[str]) -> None:
        self.terms = list(terms)
        super().__init__(message)


class TooFewPointsError(FitError, InputError):
    """Fewer usable observations than the fit needs."""


class ElementsError(InputError):
    """Orbital elements (a TLE) that cannot be used: malformed, inconsistent, too old, decayed."""


class EphemerisError(InputError):
    """A solar-system body that is not known, or a place that cannot be computed."""


class ConvergenceError(XymountError):
    """An iteration (for example the reverse pointing model) did not converge."""


class AnalysisWorkerError(XymountError):
    """The worker process running an analysis stopped before it answered (the request may be sent again)."""


# --- configuration --------------------------------------------------------------------------
class ConfigError(InputError):
    """A configuration file or setting is invalid."""


class StartupError(XymountError):
    """The service could not start; the message names the cause in one line."""


# --- hardware link --------------------------------------------------------------------------
class LinkError(XymountError):
    """Base class of errors on the link to the mount's drive electronics."""


class LinkDownError(LinkError, ConnectionError):
    """The link to the device is not connected, or was lost."""


class LinkTimeoutError(LinkError, TimeoutError):
    """The device did not answer in time."""


class BadFrameError(LinkError):
    """A reply was garbled, short, or failed its checksum: it is never turned into an angle."""


class DeviceFaultError(LinkError):
    """The device reports a fault (drive fault, stuck encoder, watchdog stop...)."""

    def __init__(self, message: str, code: int = 0) -> None:
        self.code = code
        super().__init__(message)


# --- control --------------------------------------------------------------------------------
class ControlError(XymountError):
    """The control cycle refuses a request."""


class LimitError(ControlError, InputError):
    """A target is outside the mount's limits (axis range, keyhole, horizon)."""


class StateError(ControlError):
    """A request that the current state does not allow (for example slewing while in FAULT)."""


class ParkedError(StateError):
    """A motion request while the mount is parked (unpark first)."""


class NotConnectedError(StateError):
    """A protocol client used the telescope before connecting to it (ASCOM Connected, INDI CONNECTION)."""


class ValueNotSetError(StateError):
    """A value was read before it was ever set (for example ASCOM TargetRightAscension)."""


class WorseModelError(StateError):
    """Activating a model that fits the judging observations worse than the active model does."""

    def __init__(self, message: str, candidate_psd_arcsec: float, active_psd_arcsec: float) -> None:
        super().__init__(message)
        self.candidate_psd_arcsec = candidate_psd_arcsec
        self.active_psd_arcsec = active_psd_arcsec


class NotSupportedError(ControlError):
    """A feature this mount does not have (for example a writable site through a protocol)."""


# --- storage --------------------------------------------------------------------------------
class StoreError(XymountError):
    """The database could not do what was asked."""


class StoreFullError(StoreError):
    """The disk (or the database's size limit) is full: nothing more can be written."""


class NotFoundError(StoreError, KeyError):
    """A model, observation set or calibration run that does not exist."""

    def __str__(self) -> str:  # KeyError quotes its argument; a message reads better plain.
        return str(self.args[0]) if self.args else "not found"


# --- requests -------------------------------------------------------------------------------
class UnauthorizedError(XymountError):
    """A call that needs the bearer token came without it, or with another one."""


class RequestTooLargeError(InputError):
    """A request body larger than the configured limit (it is refused before it is parsed)."""

    def __init__(self, message: str, limit_bytes: int) -> None:
        self.limit_bytes = int(limit_bytes)
        super().__init__(message)


class RateLimitError(XymountError):
    """Too many requests of one kind: try again after ``retry_after_s`` seconds."""

    def __init__(self, message: str, retry_after_s: float) -> None:
        self.retry_after_s = float(retry_after_s)
        super().__init__(message)


class BusyError(RateLimitError):
    """Every slot for heavy work (fits, suggestions, diagnoses) is taken."""


class AuditError(StoreError):
    """The audit log cannot be written, so a command that must be audited is not run."""

    def __init__(self, message: str, full: bool = False) -> None:
        self.full = bool(full)
        super().__init__(message)
