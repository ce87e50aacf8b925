"""The client's exceptions: every failure of a call carries the gRPC status code and message."""
from __future__ import annotations

import grpc

_BY_VALUE = {c.value[0]: c for c in grpc.StatusCode}


def status_code(value: int) -> grpc.StatusCode:
    """The grpc.StatusCode of a numeric code (TickError.code); UNKNOWN for a value gRPC lacks."""
    return _BY_VALUE.get(int(value), grpc.StatusCode.UNKNOWN)


class ConfigError(ValueError):
    """The connection options are unusable (a file that cannot be read, a bad PEM or token, TLS
    without a CA); raised before anything is sent. The message names the option and the file."""


class PlannerError(Exception):
    """A call the server (or the transport) refused: `code` is the grpc.StatusCode, `message`
    the server's text, `field` the request field at fault where the server names one."""

    def __init__(self, code: grpc.StatusCode, message: str, field: str = "", hint: str = ""):
        self.code = code
        self.message = message
        self.field = field
        self.hint = hint
        text = f"{code.name}: {message}"
        if field:
            text += f" (field {field})"
        if hint:
            text += f"; {hint}"
        super().__init__(text)

    @classmethod
    def from_rpc(cls, e: grpc.RpcError, hint: str = "") -> "PlannerError":
        code = e.code() if hasattr(e, "code") else grpc.StatusCode.UNKNOWN
        details = e.details() if hasattr(e, "details") else str(e)
        return cls(code or grpc.StatusCode.UNKNOWN, details or "", hint=hint)


class TickError(PlannerError):
    """One PlanStream tick was refused in band (PlanResponse.error): the session goes on, with
    its history as it was before that tick. `response` is the PlanResponse that carried it."""

    def __init__(self, error, response=None):
        super().__init__(status_code(error.code), error.message, error.field)
        self.response = response


class SessionClosed(PlannerError):
    """A tick on a session that has ended (closed, or failed with a status)."""

    def __init__(self, why: str):
        super().__init__(grpc.StatusCode.CANCELLED, why)
