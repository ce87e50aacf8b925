"""`Planner`: a connection to a dap-server (plaintext, TLS or mutual TLS, with or without the
bearer token), its unary calls, and `Session`, one PlanStream session.

The options and their environment variables are dap-cli's (src/client/connect.rs):

| argument | variable | meaning |
| --- | --- | --- |
| `ca` | `DAP_CLI_TLS_CA` | PEM CA certificate(s) that verify the server (for a self-signed one: the certificate itself); turns TLS on, as does an `https://` target |
| `server_name` | `DAP_CLI_TLS_DOMAIN` | the name the server's certificate must carry (default: the target's host) |
| `cert`, `key` | `DAP_CLI_TLS_CERT`, `DAP_CLI_TLS_KEY` | the client certificate (chain) and its key, for mutual TLS; one needs the other |
| `token_file` | `DAP_CLI_TOKEN_FILE` | the file of the bearer token (surrounding whitespace ignored) |
| `token` | | the token itself |

An argument wins over its variable (`env=False` ignores the environment). TLS verifies the server
with the given CA only: TLS without `ca` is refused before anything is sent, as dap-cli refuses
it. The token must be printable ASCII without spaces (the server's rule); it is sent as
`authorization: Bearer <token>` with every call and never printed."""
from __future__ import annotations

import collections
import os
import queue
from pathlib import Path
from typing import Any, Iterator, Mapping

import grpc

from .errors import ConfigError, PlannerError, SessionClosed, TickError
from .pb import planner_pb2 as pb
from .pb import planner_pb2_grpc as pbg

ENV = {"ca": "DAP_CLI_TLS_CA", "server_name": "DAP_CLI_TLS_DOMAIN", "cert": "DAP_CLI_TLS_CERT",
       "key": "DAP_CLI_TLS_KEY", "token_file": "DAP_CLI_TOKEN_FILE"}
NEEDS_CA = "TLS needs ca (DAP_CLI_TLS_CA): the CA that signed the server's certificate"
# Replies with decoded BEV forecasts exceed gRPC's default 4 MiB; the server bounds them itself.
MAX_MESSAGE_BYTES = 64 << 20
SESSION_TIMEOUT_S = 1800.0
_END = object()


def _pem(option: str, value, marker: str) -> bytes:
    """PEM bytes given as such, or read from the file `value`; checked to hold `marker`."""
    if isinstance(value, (bytes, bytearray)):
        data, where = bytes(value), option
    else:
        where = f"{option} {value}"
        try:
            data = Path(value).read_bytes()
        except OSError as e:
            raise ConfigError(f"{where}: cannot read: {e.strerror or e}") from None
    if marker.encode() not in data:
        raise ConfigError(f"{where}: no PEM {marker.strip('-')} in it")
    return data


def _token_text(raw: bytes | str, where: str) -> str:
    """The token of a file's bytes or an argument: trimmed, not empty, printable ASCII, no spaces."""
    if isinstance(raw, bytes):
        try:
            raw = raw.decode("ascii")
        except UnicodeDecodeError:
            raise ConfigError(f"{where}: the token is not printable ASCII") from None
    token = raw.strip()
    if not token:
        raise ConfigError(f"{where}: empty (no token)")
    if not all(33 <= ord(c) <= 126 for c in token):
        raise ConfigError(f"{where}: the token must be printable ASCII without spaces")
    return token


def _split_target(target: str) -> tuple[str, bool]:
    """`host:port` of a target given as host:port, http://host:port or https://host:port, and
    whether the scheme asks for TLS."""
    t = target.strip()
    https = t.startswith("https://")
    for scheme in ("https://", "http://"):
        if t.startswith(scheme):
            t = t[len(scheme):]
    t = t.rstrip("/")
    if not t or "/" in t:
        raise ConfigError(f"target {target!r}: expected HOST:PORT (optionally http:// or https://)")
    return t, https


class _CallDetails(collections.namedtuple("_CallDetails", ("method", "timeout", "metadata", "credentials",
                                                           "wait_for_ready", "compression")),
                   grpc.ClientCallDetails):
    pass


class _BearerToken(grpc.UnaryUnaryClientInterceptor, grpc.UnaryStreamClientInterceptor,
                   grpc.StreamUnaryClientInterceptor, grpc.StreamStreamClientInterceptor):
    """Adds `authorization: Bearer <token>` to every call of the channel (the Planner's, and
    reflection's or health's on the same channel)."""

    def __init__(self, metadata: tuple):
        self._metadata = metadata

    def _details(self, d):
        md = list(d.metadata or ()) + list(self._metadata)
        return _CallDetails(d.method, d.timeout, md, d.credentials, getattr(d, "wait_for_ready", None),
                            getattr(d, "compression", None))

    def intercept_unary_unary(self, continuation, details, request):
        return continuation(self._details(details), request)

    def intercept_unary_stream(self, continuation, details, request):
        return continuation(self._details(details), request)

    def intercept_stream_unary(self, continuation, details, request_iterator):
        return continuation(self._details(details), request_iterator)

    def intercept_stream_stream(self, continuation, details, request_iterator):
        return continuation(self._details(details), request_iterator)


def build_request(request=None, fields: Mapping[str, Any] | None = None):
    """A PlanRequest: `request` as given, or one built from keyword fields (messages, or dicts
    and lists of them, as the protobuf constructor takes them)."""
    if request is not None:
        if fields:
            raise TypeError("give a PlanRequest or keyword fields, not both")
        if not isinstance(request, pb.PlanRequest):
            raise TypeError(f"expected a dap.v1.PlanRequest, got {type(request).__name__}")
        return request
    try:
        return pb.PlanRequest(**(fields or {}))
    except (ValueError, TypeError) as e:
        raise TypeError(f"PlanRequest fields: {e}") from None


class Planner:
    """A dap-server connection. `with Planner("127.0.0.1:50051") as p: p.plan(...)`.

    `timeout` is the deadline (s) of each unary call (a call's own `timeout=` overrides it)."""

    def __init__(self, target: str, *, ca=None, cert=None, key=None, token: str | None = None,
                 token_file=None, server_name: str | None = None, timeout: float = 30.0, env: bool = True,
                 options: tuple = ()):
        given = {"ca": ca, "cert": cert, "key": key, "token_file": token_file, "server_name": server_name}
        if env:
            for name, var in ENV.items():
                # A token given as an argument wins over DAP_CLI_TOKEN_FILE too.
                if given[name] is None and os.environ.get(var) and not (name == "token_file" and token is not None):
                    given[name] = os.environ[var]
        ca, cert, key, token_file, server_name = (given[k] for k in ("ca", "cert", "key", "token_file", "server_name"))
        self.target, https = _split_target(target)
        self.timeout = timeout
        self.tls = https or any(v is not None for v in (ca, cert, key, server_name))
        self.mtls = cert is not None
        if (cert is None) != (key is None):
            raise ConfigError("cert and key go together: the client certificate needs its private key "
                              "(DAP_CLI_TLS_CERT, DAP_CLI_TLS_KEY)")
        if token is not None and token_file is not None:
            raise ConfigError("give token or token_file (DAP_CLI_TOKEN_FILE), not both")
        if token_file is not None:
            try:
                raw = Path(token_file).read_bytes()
            except OSError as e:
                raise ConfigError(f"token_file {token_file}: cannot read: {e.strerror or e}") from None
            token = _token_text(raw, f"token_file {token_file}")
        elif token is not None:
            token = _token_text(token, "token")
        self.has_token = token is not None

        opts = [("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
                ("grpc.max_send_message_length", MAX_MESSAGE_BYTES), *options]
        if self.tls:
            if ca is None:
                raise ConfigError(f"{self.target}: {NEEDS_CA}")
            root = _pem("ca", ca, "-----BEGIN CERTIFICATE-----")
            chain = _pem("cert", cert, "-----BEGIN CERTIFICATE-----") if cert is not None else None
            pkey = _pem("key", key, "PRIVATE KEY-----") if key is not None else None
            if server_name:
                opts.append(("grpc.ssl_target_name_override", server_name))
            creds = grpc.ssl_channel_credentials(root_certificates=root, private_key=pkey, certificate_chain=chain)
            channel = grpc.secure_channel(self.target, creds, options=opts)
        else:
            channel = grpc.insecure_channel(self.target, options=opts)
        if token is not None:
            channel = grpc.intercept_channel(channel, _BearerToken((("authorization", f"Bearer {token}"),)))
        # Every call on `channel` carries the token: stubs of other services (reflection,
        # health) made on it by the caller too.
        self.channel = channel
        self.stub = pbg.PlannerStub(channel)

    # -- errors -----------------------------------------------------------------------------

    def _hint(self, code: grpc.StatusCode) -> str:
        if code == grpc.StatusCode.UNAUTHENTICATED:
            if self.has_token:
                return "the server refused the bearer token"
            return "the server needs a bearer token: token=, token_file= or DAP_CLI_TOKEN_FILE"
        if code == grpc.StatusCode.UNAVAILABLE:
            if self.tls:
                return (f"no connection to {self.target}: is the server up, and did the TLS handshake fail? "
                        "Check the CA (ca, DAP_CLI_TLS_CA), the server name (server_name, DAP_CLI_TLS_DOMAIN) and, "
                        "for a server that requires mutual TLS, the client certificate (cert and key, "
                        + ("given" if self.mtls else "not given") + ")")
            return (f"no connection to {self.target}: is the server up, and does it serve TLS "
                    "(then give ca, or DAP_CLI_TLS_CA)?")
        return ""

    def error(self, e: grpc.RpcError) -> PlannerError:
        """The PlannerError of a failed call, with a hint on what to check."""
        err = PlannerError.from_rpc(e)
        return PlannerError(err.code, err.message, hint=self._hint(err.code))

    def _call(self, method, request, timeout):
        try:
            return method(request, timeout=self.timeout if timeout is None else timeout)
        except grpc.RpcError as e:
            raise self.error(e) from None

    # -- calls ------------------------------------------------------------------------------

    def model_info(self, *, timeout: float | None = None):
        """The server's ModelInfo (horizon, raster spec, vocabulary, cost)."""
        return self._call(self.stub.GetModelInfo, pb.GetModelInfoRequest(), timeout)

    def wait_ready(self, timeout: float = 30.0, poll_s: float = 0.2):
        """Waits until the server answers GetModelInfo (it may be starting); its ModelInfo. A
        refusal other than UNAVAILABLE (a token, a TLS setting) is raised at once."""
        import time

        t_end = time.monotonic() + timeout
        while True:
            try:
                return self.model_info(timeout=max(min(5.0, t_end - time.monotonic()), 0.1))
            except PlannerError as e:
                if e.code not in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED) \
                        or time.monotonic() + poll_s > t_end:
                    raise
            time.sleep(poll_s)

    def plan(self, request=None, *, timeout: float | None = None, **fields):
        """One unary Plan: a PlanRequest, or its fields as keywords; the PlanResponse."""
        return self._call(self.stub.Plan, build_request(request, fields), timeout)

    def session(self, *, timeout: float = SESSION_TIMEOUT_S, check: bool = True) -> "Session":
        """A PlanStream session (`with planner.session() as s: s.tick(...)`); `timeout` bounds
        the whole session. With `check`, an in-band refusal of a tick raises TickError."""
        return Session(self, timeout, check)

    def close(self) -> None:
        self.channel.close()

    def __enter__(self) -> "Planner":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Session:
    """One PlanStream session: each `tick` sends one PlanRequest and returns its PlanResponse,
    in order. The first tick carries the full history, every later one the newest frame (see
    the proto). A tick the server refuses in band (PlanResponse.error) raises TickError (or,
    with check=False, comes back as the response with `error` set); the session goes on. A
    status that ends the stream raises PlannerError and closes the session."""

    def __init__(self, planner: Planner, timeout: float, check: bool):
        self._planner = planner
        self._check = check
        self._q: queue.Queue = queue.Queue()
        self._closed = False
        self.ticks = 0
        self._responses = planner.stub.PlanStream(self._requests(), timeout=timeout)

    def _requests(self) -> Iterator:
        while True:
            m = self._q.get()
            if m is _END:
                return
            yield m

    @property
    def closed(self) -> bool:
        return self._closed

    def tick(self, request=None, *, check: bool | None = None, **fields):
        """Sends one tick (a PlanRequest, or its fields as keywords); its PlanResponse."""
        if self._closed:
            raise SessionClosed("the session is closed")
        req = build_request(request, fields)
        self._q.put(req)
        try:
            resp = next(self._responses)
        except StopIteration:
            self._finish()
            raise SessionClosed("the server ended the session") from None
        except grpc.RpcError as e:
            self._finish()
            raise self._planner.error(e) from None
        self.ticks += 1
        if resp.HasField("error") and (self._check if check is None else check):
            raise TickError(resp.error, resp)
        return resp

    def _finish(self) -> None:
        if not self._closed:
            self._closed = True
            self._q.put(_END)

    def close(self) -> None:
        """Ends the session: the request stream closes and the server's end is awaited."""
        if self._closed:
            return
        self._finish()
        try:
            for _ in self._responses:
                pass
        except grpc.RpcError:  # the stream may already have failed; its tick reported it
            pass

    def __enter__(self) -> "Session":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
