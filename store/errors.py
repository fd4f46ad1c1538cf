"""Errors a caller can cause and can act on. The CLI prints them as one line (exit 1) and the
web app turns them into 4xx JSON; anything else is a bug and surfaces as such."""


class FoldLoopError(Exception):
    """Base of every error a user or client can cause."""

    http_status = 400


class InvalidInput(FoldLoopError):
    """The request itself is malformed: a value outside its set, a wrong count, NaN."""

    http_status = 422


class NotFound(FoldLoopError):
    http_status = 404


class Conflict(FoldLoopError):
    """The request is well formed but contradicts the current state (a duplicate name, a round
    that is not running, a checkpoint that is not published)."""

    http_status = 409


class LeaseError(FoldLoopError):
    """A lease token that is unknown, expired, closed or held by someone else."""

    http_status = 409


class Forbidden(FoldLoopError):
    http_status = 403
