"""Sessions: one per websocket connection, each owning one row (slot) of the batched state.

A session starts a fresh episode on its first observation (a new connection never sees another
connection's memory: its slot row is reset before its first step). On the same connection a new
episode starts when the observation carries ``reset=True`` or an ``episode_id`` different from the
previous one (:func:`starts_episode`, a pure function). Slots are recycled after a session closes;
at most ``capacity`` sessions exist at once.

The table is only touched from the server's event-loop thread.
"""

from __future__ import annotations

import dataclasses
import time
import uuid
from typing import Callable

from tempofit_jax.serving.inputs import Control


class CapacityError(RuntimeError):
    """All slots are taken."""


@dataclasses.dataclass
class Session:
    sid: str
    slot: int
    opened: float
    last_seen: float
    episode_id: str | int | None = None
    started: bool = False  # False until the first observation has been stepped
    steps: int = 0
    episodes: int = 0


def starts_episode(started: bool, prev_episode_id, control: Control) -> bool:
    """Whether this observation begins a new episode (so its slot's memory is cleared first)."""
    if not started or control.reset:
        return True
    return control.episode_id is not None and control.episode_id != prev_episode_id


class SessionTable:
    def __init__(self, capacity: int, clock: Callable[[], float] = time.monotonic):
        if capacity < 1:
            raise ValueError(f"SessionTable: capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self._clock = clock
        self._free = list(range(capacity))
        self._by_id: dict[str, Session] = {}

    def __len__(self) -> int:
        return len(self._by_id)

    def open(self) -> Session:
        if not self._free:
            raise CapacityError(f"server at capacity: {self.capacity} sessions are connected")
        slot = self._free.pop(0)
        now = self._clock()
        s = Session(sid=uuid.uuid4().hex, slot=slot, opened=now, last_seen=now)
        self._by_id[s.sid] = s
        return s

    def close(self, sid: str) -> None:
        s = self._by_id.pop(sid, None)
        if s is not None:
            self._free.append(s.slot)
            self._free.sort()

    def begin_step(self, s: Session, control: Control) -> bool:
        """Record an accepted observation; returns whether it starts a new episode."""
        new_episode = starts_episode(s.started, s.episode_id, control)
        s.started = True
        if control.episode_id is not None:
            s.episode_id = control.episode_id
        elif new_episode:
            s.episode_id = None
        s.episodes += int(new_episode)
        s.steps += 1
        s.last_seen = self._clock()
        return new_episode

    def sessions(self) -> list[Session]:
        return list(self._by_id.values())
