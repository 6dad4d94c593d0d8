"""What can go wrong when a simulator serves an fgrl run."""


class FgrlError(Exception):
    """Base of every error of fgrl_client."""


class RunNotFound(FgrlError, TimeoutError):
    """No policy of the run answered the join request in time."""

    def __init__(self, run_id: str, secs: float):
        self.run_id = run_id
        self.secs = secs
        super().__init__(
            f"no fgrl run {run_id!r} answered within {secs:.0f} s: is it running "
            "(`fgrl launch` prints its run id), and is the id right?"
        )


class PolicyGone(FgrlError, TimeoutError):
    """The policy process went away and no new one answered in time."""

    def __init__(self, run_id: str, secs: float):
        self.run_id = run_id
        self.secs = secs
        super().__init__(
            f"the policy process of run {run_id!r} went away and no new one "
            f"answered within {secs:.0f} s"
        )


class Refused(FgrlError):
    """The run does not take this simulator; ``message`` is the policy's reason
    (it names the sizes, morphology or protocol versions of both sides)."""

    def __init__(self, run_id: str, message: str):
        self.run_id = run_id
        self.message = message
        super().__init__(f"run {run_id!r} refused this simulator: {message}")


class ProtocolVersionMismatch(Refused):
    """The policy speaks another protocol version or layout than this client."""


class ProtocolError(FgrlError):
    """A peer sent something this client cannot use."""


class Stopped(FgrlError):
    """SIGINT or SIGTERM arrived while the simulator waited."""

    def __init__(self) -> None:
        super().__init__("stopped by a signal")


class IceoryxError(FgrlError):
    """iceoryx2 refused an operation (the message names the channel)."""
