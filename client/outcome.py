"""How a drive ends, as the exit code of ``vertiakd drive`` and ``vertiakd demo``.

Kept free of heavy imports at module level: the CLI lists the codes in its help without loading torch.
"""

from __future__ import annotations

from enum import IntEnum


class ExitCode(IntEnum):
    """Exit codes; 2 is left to the CLI's own usage errors (a bad option)."""

    GOAL = 0  # reached the goal
    ERROR = 1  # the fleet server refused (bad key, invalid log), a bad bundle, or another failure
    TIMEOUT = 3  # the time limit passed before the goal
    STUCK = 4  # commanded to move but did not
    ROLLOVER = 5  # rolled over, or roll or pitch beyond the hard limits
    LINK_LOST = 6  # the vehicle was not found, or its stream stopped for good
    SERVER_UNREACHABLE = 7  # no prior: the fleet server cannot be reached and nothing is cached
    VEHICLE_RESET = 8  # the vehicle started an episode the client did not ask for
    INTERRUPTED = 130  # Ctrl-C or SIGTERM (demo)

    @classmethod
    def for_end(cls, end: str) -> ExitCode:
        """The code of a navigation run's ``end`` (:class:`client.vehicle_client.NavigationResult`)."""
        return _ENDS[end]

    @classmethod
    def for_error(cls, exc: BaseException) -> ExitCode | None:
        """The code of a drive or demo that failed with ``exc`` before its run ended; None for an
        exception none of the codes explains (a bug: let it propagate)."""
        import httpx
        import zenoh

        from client.link import VehicleNotFound
        from client.prior import ServerUnreachable
        from client.sdk import ApiError
        from vertiakd.bundle import BundleError

        if isinstance(exc, ApiError):  # the server answered and refused: the key, the log
            return cls.ERROR
        if isinstance(exc, ServerUnreachable | httpx.TransportError):
            return cls.SERVER_UNREACHABLE
        if isinstance(exc, VehicleNotFound | TimeoutError | zenoh.ZError):
            return cls.LINK_LOST
        if isinstance(exc, RuntimeError | BundleError | httpx.HTTPError):
            return cls.ERROR
        return None

    @classmethod
    def help(cls) -> str:
        """The codes for a command's help, one per line."""
        return "Exit codes: " + ", ".join(f"{c.value} {c.name.lower().replace('_', ' ')}" for c in cls) + "."


_ENDS = {
    "goal": ExitCode.GOAL,
    "time_limit": ExitCode.TIMEOUT,
    "stuck": ExitCode.STUCK,
    "rollover": ExitCode.ROLLOVER,
    "vehicle_lost": ExitCode.LINK_LOST,
    "vehicle_reset": ExitCode.VEHICLE_RESET,
}
