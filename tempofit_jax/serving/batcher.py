"""Micro-batching: requests from concurrent sessions that arrive together share one engine call.

``submit(slot, row, reset)`` queues a request and awaits its actions. The loop takes the first
queued request, then waits at most ``window_s`` for more, and stops waiting early as soon as
every connected session has a request queued (so one client pays no window at all) or the batch
is full. The engine call runs in a single worker thread, so the event loop keeps serving sockets,
health checks and queueing the next batch meanwhile. An engine error fails only the requests of
that batch; the loop keeps running.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import time
from typing import Callable

import numpy as np

from tempofit_jax.serving.engine import BatchEngine
from tempofit_jax.serving.inputs import RowInput


@dataclasses.dataclass
class BatchInfo:
    batch_size: int  # requests in the engine call that served this one
    queue_ms: float  # from submit to the engine call starting
    step_ms: float  # the engine call (device step + transfers)


@dataclasses.dataclass
class _Request:
    slot: int
    row: RowInput
    reset: bool
    t_submit: float
    future: asyncio.Future


class MicroBatcher:
    def __init__(self, engine: BatchEngine, window_s: float, n_connected: Callable[[], int]):
        if window_s < 0:
            raise ValueError(f"MicroBatcher: window_s must be >= 0, got {window_s}")
        self.engine = engine
        self.window_s = window_s
        self._n_connected = n_connected
        self._queue: asyncio.Queue[_Request] = asyncio.Queue()
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="engine")
        self.batch_sizes: dict[int, int] = {}  # batch size -> number of engine calls (bounded)

    async def submit(self, slot: int, row: RowInput, reset: bool) -> tuple[np.ndarray, BatchInfo]:
        fut = asyncio.get_running_loop().create_future()
        await self._queue.put(_Request(slot, row, reset, time.perf_counter(), fut))
        return await fut

    async def _collect(self) -> list[_Request]:
        loop = asyncio.get_running_loop()
        batch = [await self._queue.get()]
        deadline = loop.time() + self.window_s
        while len(batch) < self.engine.capacity:
            if not self._queue.empty():
                batch.append(self._queue.get_nowait())
                continue
            if len(batch) >= self._n_connected():
                break
            remaining = deadline - loop.time()
            if remaining <= 0:
                break
            try:
                batch.append(await asyncio.wait_for(self._queue.get(), remaining))
            except asyncio.TimeoutError:
                break
        return batch

    async def run(self) -> None:
        """Serve batches until cancelled."""
        loop = asyncio.get_running_loop()
        try:
            while True:
                batch = await self._collect()
                live = [r for r in batch if not r.future.done()]
                if not live:
                    continue
                rows = {r.slot: (r.row, r.reset) for r in live}
                if len(rows) != len(live):  # one request per session at a time: a protocol bug
                    for r in live:
                        r.future.set_exception(RuntimeError("two requests for one slot in a batch"))
                    continue
                t_start = time.perf_counter()
                try:
                    out, step_ms = await loop.run_in_executor(self._pool, self.engine.run, rows)
                except Exception as e:  # noqa: BLE001 - reported to the clients of this batch
                    for r in live:
                        if not r.future.done():
                            r.future.set_exception(e)
                    continue
                self.batch_sizes[len(live)] = self.batch_sizes.get(len(live), 0) + 1
                for r in live:
                    if not r.future.done():
                        info = BatchInfo(len(live), (t_start - r.t_submit) * 1e3, step_ms)
                        r.future.set_result((out[r.slot], info))
        finally:
            self._pool.shutdown(wait=False, cancel_futures=True)
