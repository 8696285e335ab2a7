"""The gateway's HTTP server: uvicorn's HTTP/1.1 protocol with limits a public page needs.

- A connection must send a request's head (request line and headers) within HEADER_TIMEOUT
  seconds of opening, or of its first byte after a previous response; else it is closed. An
  idle or slow-header connection ("slowloris") therefore holds nothing for long. Between
  requests uvicorn's keep-alive timeout (KEEP_ALIVE_TIMEOUT) closes idle connections.
- At most `max_connections` are open at once: one more gets a 503 and is closed at once.
- Bodies are bounded and timed by `web.Guard`; the request handlers run on Starlette's thread
  pool (anyio's default, 40 threads), so threads are bounded too.
"""
from __future__ import annotations

import asyncio
import logging

import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from services.gateway.limits import HEADER_TIMEOUT, KEEP_ALIVE_TIMEOUT, MAX_CONNECTIONS

log = logging.getLogger("gateway")
BUSY = (b"HTTP/1.1 503 Service Unavailable\r\ncontent-type: text/plain; charset=utf-8\r\nconnection: close\r\n"
        b"retry-after: 30\r\ncontent-length: 45\r\n\r\nThe server is busy: please try again shortly.")


def guarded_protocol(max_connections: int = MAX_CONNECTIONS, header_timeout: float = HEADER_TIMEOUT):
    """An H11Protocol class with the head timeout and the connection cap."""

    class Guarded(H11Protocol):
        head_timer: asyncio.TimerHandle | None = None

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            if len(self.connections) > max_connections:
                log.warning("%d connections open, the most this gateway takes: one more refused", max_connections)
                transport.write(BUSY)
                transport.close()
                return
            self._await_head()

        def _await_head(self) -> None:
            if self.head_timer is None:
                self.head_timer = self.loop.call_later(header_timeout, self._head_timed_out)

        def _between_requests(self) -> bool:
            return self.cycle is None or self.cycle.response_complete

        def _head_timed_out(self) -> None:
            self.head_timer = None
            if self._between_requests() and not self.transport.is_closing():
                self.transport.close()

        def data_received(self, data: bytes) -> None:
            if self._between_requests():
                self._await_head()  # a new request's first bytes: its head has HEADER_TIMEOUT from now
            super().data_received(data)
            if self.head_timer is not None and not self._between_requests():  # the head is in
                self.head_timer.cancel()
                self.head_timer = None

        def on_response_complete(self) -> None:
            if self.head_timer is not None:  # until the next request's first byte, keep-alive's timeout applies
                self.head_timer.cancel()
                self.head_timer = None
            super().on_response_complete()

        def connection_lost(self, exc) -> None:
            if self.head_timer is not None:
                self.head_timer.cancel()
                self.head_timer = None
            super().connection_lost(exc)

    return Guarded


def http_server(app, host: str, port: int, max_connections: int = MAX_CONNECTIONS,
                header_timeout: float = HEADER_TIMEOUT) -> uvicorn.Server:
    return uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level="warning", access_log=False,
                                         http=guarded_protocol(max_connections, header_timeout),
                                         timeout_keep_alive=KEEP_ALIVE_TIMEOUT, ws="none", lifespan="off"))
