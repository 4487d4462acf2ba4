"""What can go wrong between processes, as exceptions: the bus raises the kinds of
:class:`BusError` (Unavailable, Cancelled, RequestFailed), a request handler raises
:class:`ServiceError` for a clean error reply.

A module of its own so that a core that only answers requests (a robot's table, say)
can raise them without importing Zenoh.
"""


class BusError(Exception):
    """Base of the bus's errors."""


class Unavailable(BusError):
    """Nobody serves the key expression (the service is down or not started)."""


class RequestFailed(BusError):
    """The service answered with an error reply."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


class Cancelled(Unavailable):
    """The request was cancelled by :meth:`Bus.cancel_requests` (this process is stopping).
    An :class:`Unavailable`: callers that handle a peer being away handle this too."""


class Conflict(BusError):
    """Another process already holds the claim (two robots with one id)."""


class ServiceError(Exception):
    """Raised by a request handler for a clean, user-facing error reply."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code
        self.message = message
