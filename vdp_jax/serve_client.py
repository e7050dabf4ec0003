"""A client of ``vdp_jax.serve`` that reconnects with exponential backoff.

openpi-client's ``WebsocketClientPolicy`` speaks the same protocol but gives up when a connection
is refused and when the server goes away; a long evaluation outlives a server restart with this
one instead:

    client = Client("127.0.0.1", 8000)           # waits (backoff) until the server accepts
    client.metadata["cameras"], client.metadata["action_horizon"]
    reply = client.infer(frame)                  # {"actions": (Ha, 7), "server_timing": {...}}

Needs only numpy, msgpack and websockets (no JAX), like ``vdp_jax.wire``.

After a reconnection the server holds no history for this client: the next frame fills the
history as at an episode start (the server's module docstring).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from typing import Any, Self

from vdp_jax import wire


class ServerError(RuntimeError):
  """The server answered a request with an error (a text frame): the message names the key,
  the expected shape/dtype and the received one. Same text as openpi-client's RuntimeError."""


def connect(
  uri: str,
  timeout_s: float = 30.0,
  backoff_s: float = 0.05,
  max_backoff_s: float = 2.0,
  sleep: Callable[[float], None] = time.sleep,
):
  """(connection, metadata dict, attempts): connects to ``uri``, retrying a refused or failed
  connection with delays backoff_s, 2 backoff_s, ... (at most max_backoff_s) for up to timeout_s.

  Raises:
    ConnectionError: naming the uri, the attempts and the last error, after timeout_s.
  """
  from websockets.exceptions import WebSocketException  # pylint: disable=import-outside-toplevel
  from websockets.sync import client as ws_client  # pylint: disable=import-outside-toplevel

  deadline = time.monotonic() + timeout_s
  delay, attempts = backoff_s, 0
  while True:
    attempts += 1
    try:
      # Entered as a context manager (websockets >= 17.1 deprecates a bare connect()); close() ends it.
      opened = ws_client.connect(uri, compression=None, max_size=None, open_timeout=max(1.0, timeout_s))
      connection = contextlib.ExitStack().enter_context(opened)
      metadata = wire.unpackb(connection.recv())
      return connection, metadata, attempts
    except (OSError, TimeoutError, EOFError, WebSocketException) as err:  # refused, or closed mid-handshake
      last = err
    remaining = deadline - time.monotonic()
    if remaining <= 0:
      raise ConnectionError(
        f"{uri}: no policy server after {attempts} attempts in {timeout_s} s; last error: {last!r}"
      )
    sleep(min(delay, remaining))
    delay = min(2 * delay, max_backoff_s)


class Client:
  """A synchronous policy client; ``infer`` reconnects (with backoff) and resends once when the
  connection drops.

  Attributes:
    metadata: the server's metadata dict (cameras, image_size, action_horizon, ...).
    reconnects: how many times the connection was made again after the first.
    attempts: connection attempts of the last (re)connection.
  """

  def __init__(
    self,
    host: str = "127.0.0.1",
    port: int = 8000,
    timeout_s: float = 30.0,
    backoff_s: float = 0.05,
    max_backoff_s: float = 2.0,
  ):
    self.uri = host if host.startswith("ws") else f"ws://{host}:{port}"
    self.timeout_s, self.backoff_s, self.max_backoff_s = timeout_s, backoff_s, max_backoff_s
    self.reconnects = 0
    self._connection, self.metadata, self.attempts = connect(self.uri, timeout_s, backoff_s, max_backoff_s)

  def _reconnect(self) -> None:
    self.close()
    self._connection, self.metadata, self.attempts = connect(
      self.uri, self.timeout_s, self.backoff_s, self.max_backoff_s
    )
    self.reconnects += 1

  def _round_trip(self, data: bytes) -> Any:
    self._connection.send(data)
    reply = self._connection.recv()
    if isinstance(reply, str):
      raise ServerError(f"Error in inference server:\n{reply}")
    return wire.unpackb(reply)

  def infer(self, frame: dict[str, Any]) -> dict[str, Any]:
    """One request (a frame of the server's module docstring) -> its reply dict."""
    from websockets.exceptions import ConnectionClosed  # pylint: disable=import-outside-toplevel

    data = wire.packb(frame)
    try:
      return self._round_trip(data)
    except (ConnectionClosed, OSError):
      self._reconnect()
      return self._round_trip(data)

  def close(self) -> None:
    try:
      self._connection.close()
    except Exception:  # noqa: BLE001, S110 (closing a connection already gone)
      pass  # already gone

  def __enter__(self) -> Self:
    return self

  def __exit__(self, *exc) -> None:
    self.close()
