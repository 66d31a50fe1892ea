"""A real uvicorn server in a daemon thread on 127.0.0.1, port 0 (demo and tests).

Binding the socket first and passing it to uvicorn gives the port before the
server runs; uvicorn exits (SystemExit) when the app's lifespan refuses to start,
e.g. on an un-migrated database, which ``start`` reports as ``False``.
"""

from __future__ import annotations

import socket
import threading
import time
from typing import Any

import uvicorn

# uvicorn waits for every open response before it stops; Server-Sent Events (the dashboard's
# live view) never end, so without a limit a coordinator watched by a browser would not stop.
GRACEFUL_SECONDS = 10  # uvicorn takes whole seconds


class ThreadedServer:
    def __init__(
        self, app: Any, *, name: str = "ccert-api", graceful_seconds: int = GRACEFUL_SECONDS
    ) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind(("127.0.0.1", 0))
        self.port = int(self._sock.getsockname()[1])
        self.url = f"http://127.0.0.1:{self.port}"
        self.server = uvicorn.Server(
            uvicorn.Config(
                app,
                log_level="warning",
                lifespan="on",
                log_config=None,
                timeout_graceful_shutdown=graceful_seconds,
            )
        )
        self.thread = threading.Thread(target=self._run, name=name, daemon=True)

    def _run(self) -> None:
        try:
            self.server.run(sockets=[self._sock])
        except SystemExit:  # uvicorn exits on a failed lifespan start-up
            pass
        finally:
            self._sock.close()

    def start(self, timeout: float = 30.0) -> bool:
        """Start and wait until serving; False if it stopped or timed out first."""
        self.thread.start()
        deadline = time.monotonic() + timeout
        while not self.server.started and self.thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.02)
        return bool(self.server.started)

    def stop(self) -> None:
        self.server.should_exit = True
        if self.thread.is_alive():
            self.thread.join(timeout=30)
