"""Websocket policy server speaking openpi's protocol (works with an unmodified ``openpi-client``).

Protocol (as openpi's ``WebsocketPolicyServer``): on connect the server sends one msgpack-numpy
metadata dict; then every binary frame from the client is an observation dict and is answered by
one binary frame holding ``{"actions": float32 [AH, robot_action_dim], "server_timing": {...},
"policy_timing": {...}}``. A bad observation is answered by a *text* frame with the error (the
stock client raises it as ``RuntimeError``); unlike openpi the connection stays open, the session
keeps its memory and nobody else is affected. ``GET /healthz`` on the same port answers 200 with
a one-line JSON status.

Sessions: one per connection (see ``sessions.py``); episode control keys ``episode_id`` and
``reset`` (see ``spec.CONTROL_KEYS``). A connection idle for ``idle_timeout_s`` is closed and its
slot freed. When all slots are taken a new connection is closed with code 1013 (try again later).

``server_timing`` (milliseconds): ``infer_ms`` message received -> actions ready (includes
queueing), ``queue_ms`` waiting for the batch, ``step_ms`` the batched engine call,
``batch_size``, and from the second message on ``prev_total_ms`` (the previous message's
receive -> send time), as openpi reports it.
"""

from __future__ import annotations

import asyncio
import dataclasses
import http
import json
import logging
import threading
import time
from typing import Any

import websockets
from websockets.asyncio.server import ServerConnection, serve

from tempofit_jax.serving import codec
from tempofit_jax.serving.batcher import MicroBatcher
from tempofit_jax.serving.engine import BatchEngine
from tempofit_jax.serving.inputs import InputError, PromptEncoder, parse_observation
from tempofit_jax.serving.normalize import NormStats
from tempofit_jax.serving.outputs import map_actions
from tempofit_jax.serving.sessions import CapacityError, SessionTable
from tempofit_jax.serving.spec import ModelIO, RobotSpec, check_compatible

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class ServerConfig:
    """window_ms: batching window; idle_timeout_s: close silent connections after this long;
    max_message_bytes: largest accepted frame."""

    window_ms: float = 5.0
    idle_timeout_s: float = 300.0
    max_message_bytes: int = 64 * 2**20

    def __post_init__(self):
        if self.window_ms < 0 or self.idle_timeout_s <= 0 or self.max_message_bytes < 1024:
            raise ValueError(f"ServerConfig: bad values {self}")


class PolicyServer:
    def __init__(
        self,
        engine: BatchEngine,
        robot: RobotSpec,
        encode: PromptEncoder,
        *,
        norm: NormStats | None = None,
        metadata: dict[str, Any] | None = None,
        config: ServerConfig = ServerConfig(),
    ):
        check_compatible(robot, engine.model)
        self.engine = engine
        self.model: ModelIO = engine.model
        self.robot = robot
        self.encode = encode
        self.norm = norm
        self.config = config
        self.sessions = SessionTable(engine.capacity)
        self.batcher = MicroBatcher(engine, config.window_ms / 1e3, lambda: len(self.sessions))
        self._metadata = {
            **(metadata or {}),
            **robot.metadata(),
            "server": "tempofit-jax",
            "action_horizon": self.model.action_horizon,
            "max_sessions": engine.capacity,
            "idle_timeout_s": config.idle_timeout_s,
            "batch_window_ms": config.window_ms,
        }

    # -- HTTP ---------------------------------------------------------------------------------
    def _process_request(self, connection: ServerConnection, request):
        if request.path == "/healthz":
            status = {"status": "ok", "sessions": len(self.sessions), "max_sessions": self.engine.capacity}
            return connection.respond(http.HTTPStatus.OK, json.dumps(status) + "\n")
        return None

    # -- one connection -----------------------------------------------------------------------
    async def _handler(self, ws: ServerConnection) -> None:
        try:
            session = self.sessions.open()
        except CapacityError as e:
            await ws.close(code=1013, reason=str(e))
            return
        try:
            await ws.send(codec.pack({**self._metadata, "session_id": session.sid}))
            prev_total_ms = None
            while True:
                try:
                    msg = await asyncio.wait_for(ws.recv(), self.config.idle_timeout_s)
                except asyncio.TimeoutError:
                    await ws.close(code=1000, reason=f"idle for {self.config.idle_timeout_s:g} s")
                    return
                t0 = time.perf_counter()
                reply = await self._answer(session, msg)
                if isinstance(reply, dict):
                    reply["server_timing"]["infer_ms"] = (time.perf_counter() - t0) * 1e3
                    if prev_total_ms is not None:
                        reply["server_timing"]["prev_total_ms"] = prev_total_ms
                    await ws.send(codec.pack(reply))
                else:
                    await ws.send(reply)
                prev_total_ms = (time.perf_counter() - t0) * 1e3
        except websockets.ConnectionClosed:
            pass
        finally:
            self.sessions.close(session.sid)

    async def _answer(self, session, msg) -> dict | str:
        """An action dict, or an error string for the client."""
        if isinstance(msg, str):
            return "bad message: expected a binary msgpack frame, got a text frame"
        try:
            raw = codec.unpack(msg)
            row, control = parse_observation(raw, self.robot, self.model, self.encode, self.norm)
        except (codec.WireError, InputError) as e:
            return f"bad observation: {e}"
        new_episode = self.sessions.begin_step(session, control)
        try:
            chunk, info = await self.batcher.submit(session.slot, row, new_episode)
            out = map_actions(chunk, self.robot, self.norm, self.model.action_dim)
        except Exception as e:  # noqa: BLE001 - the session and the server survive
            log.exception("policy step failed")
            return f"policy step failed: {type(e).__name__}: {e}"
        out["server_timing"] = {
            "queue_ms": info.queue_ms,
            "step_ms": info.step_ms,
            "batch_size": info.batch_size,
        }
        out["policy_timing"] = {"infer_ms": info.step_ms}
        out["episode_start"] = new_episode
        return out

    # -- lifecycle ----------------------------------------------------------------------------
    async def serve(self, host: str, port: int, *, ready=None, stop: asyncio.Event | None = None) -> None:
        """Serve until ``stop`` is set (forever if None). ``ready(port)`` is called once bound."""
        batch_task = asyncio.create_task(self.batcher.run())
        try:
            async with serve(
                self._handler,
                host,
                port,
                process_request=self._process_request,
                compression=None,
                max_size=self.config.max_message_bytes,
            ) as srv:
                bound = srv.sockets[0].getsockname()[1]
                log.info("serving on %s:%d", host, bound)
                if ready is not None:
                    ready(bound)
                await (stop.wait() if stop is not None else asyncio.Future())
        finally:
            batch_task.cancel()
            await asyncio.gather(batch_task, return_exceptions=True)


class ServerThread:
    """Run a :class:`PolicyServer` on a background event-loop thread (tests, benchmarks)."""

    def __init__(self, server: PolicyServer, host: str = "127.0.0.1", port: int = 0):
        self.server, self.host, self._port_req = server, host, port
        self.port: int | None = None
        self._ready = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="policy-server", daemon=True)

    def _main(self) -> None:
        async def go():
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()

            def ready(port):
                self.port = port
                self._ready.set()

            await self.server.serve(self.host, self._port_req, ready=ready, stop=self._stop)

        try:
            asyncio.run(go())
        except BaseException as e:  # noqa: BLE001 - surfaced by start()
            self._error = e
            self._ready.set()

    def start(self, timeout: float = 30.0) -> int:
        self._thread.start()
        if not self._ready.wait(timeout):
            raise TimeoutError(f"policy server did not start within {timeout} s")
        if self._error is not None:
            raise RuntimeError("policy server failed to start") from self._error
        return self.port

    def stop(self, timeout: float = 10.0) -> None:
        if self._loop is not None and self._stop is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise TimeoutError(f"policy server did not stop within {timeout} s")

    def __enter__(self) -> "ServerThread":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
