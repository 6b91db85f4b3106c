"""Time limits on what a client sends: its request headers and its request body.

uvicorn closes a keep-alive connection that stays idle between requests
(``timeout_keep_alive``) and refuses connections beyond ``limit_concurrency`` with a 503,
but waits forever for the rest of a request's headers or body, so a client that opens
connections and stalls (slowloris) holds a task, a descriptor and, mid-upload, an upload
folder each, for as long as it likes. Two guards close that:

- :func:`header_guarded` subclasses uvicorn's HTTP protocol: from the moment a
  connection opens, or the first bytes of a next request arrive, the request's headers
  must be complete within ``header_timeout`` seconds, else the server answers 408 and
  closes the connection (no task was started for it); beyond :data:`MAX_HEADER_BYTES`
  of them it answers 431 and closes it (uvicorn's httptools protocol would buffer any
  amount: 100 MB of headers sent within the timeout took 113 MB).
- :class:`BodyTimeout`, an ASGI middleware, wraps ``receive``: each next chunk of a
  request body must arrive within ``body_timeout`` seconds of the last, else the request
  fails with 408 and ``Connection: close`` (an upload in progress is discarded by its
  route, as on every failure).
"""

from __future__ import annotations

import asyncio
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from wavetex.server.errors import BodyTimedOut

_TIMEOUT_BODY = (
    b'{"error": {"type": "HeaderTimeout", "message": "the request headers were not sent'
    b' in time (WAVETEX_HEADER_TIMEOUT_S)"}}'
)
HEADER_TIMEOUT_ANSWER = (
    b"HTTP/1.1 408 Request Timeout\r\ncontent-type: application/json\r\n"
    b"connection: close\r\ncontent-length: %d\r\n\r\n%s" % (len(_TIMEOUT_BODY), _TIMEOUT_BODY)
)
MAX_HEADER_BYTES = 64 << 10  # a request line and headers (nginx's default: 4 x 8 KiB)
_LARGE_BODY = (
    b'{"error": {"type": "HeadersTooLarge", "message": "the request line and headers'
    b' exceed %d bytes"}}' % MAX_HEADER_BYTES
)
HEADERS_TOO_LARGE_ANSWER = (
    b"HTTP/1.1 431 Request Header Fields Too Large\r\ncontent-type: application/json\r\n"
    b"connection: close\r\ncontent-length: %d\r\n\r\n%s" % (len(_LARGE_BODY), _LARGE_BODY)
)


def header_guarded(base: type[Any], header_timeout: float) -> type[Any]:
    """A subclass of the uvicorn protocol ``base`` (``HttpToolsProtocol`` or
    ``H11Protocol``: both keep the request in progress as ``cycle``) that closes a
    connection whose request headers take more than ``header_timeout`` seconds.

    A request's headers are complete when the protocol starts a new ``cycle`` for it; so
    the timer, armed when the connection opens and whenever data arrives while no request
    is in progress, notes the cycle it saw, and when it fires with that cycle unchanged
    the headers never came."""

    class HeaderGuarded(base):
        _header_timer: asyncio.TimerHandle | None = None
        _header_bytes = 0  # received since the timer was armed, the headers incomplete

        def connection_made(self, transport: Any) -> None:
            super().connection_made(transport)
            self._arm_header_timer()

        def data_received(self, data: bytes) -> None:
            # a next request can only begin once the last one's body has all arrived: a
            # body still coming after an early answer (a 413 from its Content-Length) is
            # not the next request's headers
            idle = self.cycle is None or (self.cycle.response_complete and not self.cycle.more_body)
            if self._header_timer is None and idle:
                self._arm_header_timer()
            seen = self.cycle
            super().data_received(data)
            if self.cycle is not seen:
                self._cancel_header_timer()
                self._header_bytes = 0
            elif self._header_timer is not None:  # still in the headers: bounded
                self._header_bytes += len(data)
                if self._header_bytes > MAX_HEADER_BYTES and not self.transport.is_closing():
                    self._cancel_header_timer()
                    self.transport.write(HEADERS_TOO_LARGE_ANSWER)
                    self.transport.close()

        def connection_lost(self, exc: Exception | None) -> None:
            self._cancel_header_timer()
            super().connection_lost(exc)

        def _arm_header_timer(self) -> None:
            self._cancel_header_timer()
            self._header_bytes = 0
            self._header_timer = self.loop.call_later(
                header_timeout, self._header_timed_out, self.cycle
            )

        def _cancel_header_timer(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _header_timed_out(self, seen: Any) -> None:
            self._header_timer = None
            if self.cycle is seen and not self.transport.is_closing():
                self.transport.write(HEADER_TIMEOUT_ANSWER)
                self.transport.close()

    HeaderGuarded.__name__ = HeaderGuarded.__qualname__ = f"HeaderGuarded{base.__name__}"
    return HeaderGuarded


def http_protocol(header_timeout: float) -> type[Any]:
    """uvicorn's HTTP protocol (httptools where installed, as uvicorn's ``auto``; else
    h11) with the header timeout of :func:`header_guarded`."""
    try:
        from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

        return header_guarded(HttpToolsProtocol, header_timeout)
    except ImportError:
        from uvicorn.protocols.http.h11_impl import H11Protocol

        return header_guarded(H11Protocol, header_timeout)


class BodyTimeout:
    """ASGI middleware: an HTTP request whose next body chunk takes more than ``seconds``
        fails with 408 (``Connection: close``); once the body is complete, ``receive`` (then
    only awaited for a disconnect, by a streaming answer) has no limit."""

    def __init__(self, app: ASGIApp, seconds: float) -> None:
        self.app, self.seconds = app, seconds

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        seconds = self.seconds
        complete = False  # then receive() only waits for a disconnect: no limit

        async def timed_receive() -> Message:
            nonlocal complete
            if complete:
                return await receive()
            try:
                message = await asyncio.wait_for(receive(), seconds)
            except TimeoutError:
                raise BodyTimedOut(
                    f"the request body stalled for {seconds:g} s (WAVETEX_BODY_TIMEOUT_S)"
                ) from None
            complete = message["type"] != "http.request" or not message.get("more_body", False)
            return message

        await self.app(scope, timed_receive, send)
