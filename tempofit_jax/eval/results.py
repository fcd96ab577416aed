"""Per-(variant, task) episode outcomes and their summaries (plain data, JSON round-trip)."""

from __future__ import annotations

import dataclasses

import numpy as np

from tempofit_jax.eval.wilson import wilson_interval


@dataclasses.dataclass(frozen=True)
class TaskResult:
    """Outcomes of the N seeded episodes of one variant on one task.

    success: [N] bool per episode; length: [N] int control steps until success / the limit;
    subgoals: [N] int, how many of the task's ``n_subgoals`` ordered subgoals each episode met
    (graded progress; empty when not recorded); handover: [N] int, the control step from which
    the policy acted after the expert led the episode to the task's memory decision (``eval
    --handover``; -1: the expert never got there), empty when the policy acted throughout;
    decision: [N] int, what the episode committed to at the task's memory decision
    (``Task.decision``: 1 right, -1 wrong, 0 never decided or never got there), empty when not
    recorded.
    """

    task: str
    success: tuple[bool, ...]
    length: tuple[int, ...]
    subgoals: tuple[int, ...] = ()
    n_subgoals: int = 0
    handover: tuple[int, ...] = ()
    decision: tuple[int, ...] = ()

    def __post_init__(self):
        if len(self.success) != len(self.length) or not self.success:
            raise ValueError(
                f"TaskResult({self.task}): need N >= 1 successes and lengths of equal count, "
                f"got {len(self.success)} and {len(self.length)}"
            )
        if self.subgoals and (len(self.subgoals) != len(self.success) or self.n_subgoals < 1
                              or not all(0 <= g <= self.n_subgoals for g in self.subgoals)):
            raise ValueError(f"TaskResult({self.task}): subgoals must be N={len(self.success)} counts in "
                             f"[0, n_subgoals={self.n_subgoals}], got {self.subgoals}")
        if self.handover and (len(self.handover) != len(self.success) or min(self.handover) < -1
                              or any(h > l for h, l in zip(self.handover, self.length))):
            raise ValueError(f"TaskResult({self.task}): handover must be N={len(self.success)} steps in "
                             f"[-1, the episode's length], got {self.handover}")
        if self.decision and (len(self.decision) != len(self.success) or not set(self.decision) <= {-1, 0, 1}):
            raise ValueError(f"TaskResult({self.task}): decision must be N={len(self.success)} values in "
                             f"{{-1, 0, 1}}, got {self.decision}")

    @property
    def decisions(self) -> tuple[int, int, int] | None:
        """(right, wrong, undecided) episode counts at the memory decision (None: not recorded)."""
        if not self.decision:
            return None
        d = np.asarray(self.decision)
        return int((d == 1).sum()), int((d == -1).sum()), int((d == 0).sum())

    @property
    def handed_over(self) -> int | None:
        """Episodes the expert led to the memory decision and left to the policy (None: no
        handover was run)."""
        return None if not self.handover else int(sum(h >= 0 for h in self.handover))

    @property
    def subgoal_frac(self) -> float | None:
        """Mean fraction of the ordered subgoals met (None when not recorded)."""
        if not self.subgoals:
            return None
        return float(np.mean(self.subgoals)) / self.n_subgoals

    @property
    def n(self) -> int:
        return len(self.success)

    def head(self, n: int) -> "TaskResult":
        """The first ``n`` episodes (1 <= n <= N; every recorded column cut alike): what a packed
        run cut short after n episodes had measured of this row."""
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= self.n:
            raise ValueError(f"TaskResult({self.task}).head: n must be an int in [1, {self.n}], got {n!r}")
        cut = lambda col: col[:n]
        return dataclasses.replace(self, success=cut(self.success), length=cut(self.length),
                                   subgoals=cut(self.subgoals), handover=cut(self.handover),
                                   decision=cut(self.decision))

    @property
    def successes(self) -> int:
        return int(sum(bool(s) for s in self.success))

    @property
    def rate(self) -> float:
        return self.successes / self.n

    @property
    def ci(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.n)

    @property
    def mean_length(self) -> float:
        return float(np.mean(self.length))

    def to_json(self) -> dict:
        lo, hi = self.ci
        out = {"task": self.task, "n": self.n, "successes": self.successes, "rate": self.rate,
               "ci95": [lo, hi], "mean_length": self.mean_length,
               "success": [bool(s) for s in self.success], "length": [int(l) for l in self.length]}
        if self.subgoals:
            out.update(subgoals=[int(g) for g in self.subgoals], n_subgoals=self.n_subgoals,
                       subgoal_frac=self.subgoal_frac)
        if self.handover:
            out.update(handover=[int(h) for h in self.handover], handed_over=self.handed_over)
        if self.decision:
            right, wrong, undecided = self.decisions
            out.update(decision=[int(x) for x in self.decision], decided_right=right, decided_wrong=wrong,
                       undecided=undecided)
        return out

    @staticmethod
    def from_json(d: dict) -> "TaskResult":
        return TaskResult(d["task"], tuple(bool(s) for s in d["success"]), tuple(int(l) for l in d["length"]),
                          tuple(int(g) for g in d.get("subgoals", ())), int(d.get("n_subgoals", 0)),
                          tuple(int(h) for h in d.get("handover", ())), tuple(int(x) for x in d.get("decision", ())))


Results = dict[str, dict[str, TaskResult]]  # variant -> task -> outcomes


def _paired_split(name: str, base: TaskResult, other: TaskResult, a, b) -> tuple[int, int]:
    """(episodes where ``b`` > ``a``, episodes where ``b`` < ``a``) over the same seeded episodes
    of ``base`` and ``other`` (per-episode scores ``a`` of base, ``b`` of other)."""
    if base.n != other.n or base.task != other.task:
        raise ValueError(f"{name}: {base.task} x{base.n} vs {other.task} x{other.n} are not the same episodes")
    return int(sum(y > x for x, y in zip(a, b))), int(sum(y < x for x, y in zip(a, b)))


def paired_subgoals(base: TaskResult, other: TaskResult) -> tuple[int, int]:
    """(episodes where ``other`` met more subgoals than ``base``, episodes where it met fewer),
    episode by episode: both ran the same seeded episodes (the harness guarantees it)."""
    if not base.subgoals or not other.subgoals:
        raise ValueError(f"paired_subgoals({base.task}): both results need per-episode subgoals")
    return _paired_split("paired_subgoals", base, other, base.subgoals, other.subgoals)


def paired_successes(base: TaskResult, other: TaskResult) -> tuple[int, int]:
    """(episodes ``other`` solved and ``base`` did not, episodes ``base`` solved and ``other``
    did not), episode by episode over the same seeded episodes."""
    return _paired_split("paired_successes", base, other, tuple(map(bool, base.success)),
                         tuple(map(bool, other.success)))


def paired_decisions(base: TaskResult, other: TaskResult) -> tuple[int, int]:
    """(episodes where ``other`` chose right at the memory decision and ``base`` did not,
    episodes where ``base`` did and ``other`` did not), episode by episode."""
    if not base.decision or not other.decision:
        raise ValueError(f"paired_decisions({base.task}): both results need per-episode decisions")
    return _paired_split("paired_decisions", base, other, tuple(d == 1 for d in base.decision),
                         tuple(d == 1 for d in other.decision))


def failure_split(r: TaskResult, limit: int) -> tuple[np.ndarray, np.ndarray]:
    """(timed out, ended early): bool [N] masks of the failed episodes of ``r`` that ran to the
    task's step limit ``limit``, and of those the task ended before it by a failure condition
    (e.g. "done" pressed at a wrong count, a third cube in the bin). A failure condition met at
    the very last step counts as a timeout. Refused: a limit below 1, an episode longer than
    the limit (the result is not of that limit)."""
    if isinstance(limit, bool) or not isinstance(limit, int) or limit < 1:
        raise ValueError(f"failure_split({r.task}): limit must be an int >= 1, got {limit!r}")
    length, ok = np.asarray(r.length), np.asarray(r.success, bool)
    if (length > limit).any():
        raise ValueError(f"failure_split({r.task}): episode lengths up to {int(length.max())} exceed the "
                         f"step limit {limit}; pass the limit the episodes ran under")
    return ~ok & (length >= limit), ~ok & (length < limit)


def pooled(results: dict[str, TaskResult], tasks=None) -> TaskResult:
    """All episodes of the given tasks (default: all) pooled into one ``TaskResult`` ("mean")."""
    tasks = list(results) if tasks is None else list(tasks)
    succ = tuple(s for t in tasks for s in results[t].success)
    length = tuple(l for t in tasks for l in results[t].length)
    return TaskResult("mean", succ, length)


def pooled_subgoal_frac(results: dict[str, TaskResult], tasks=None) -> float | None:
    """Mean over all episodes of the given tasks (default: all) of the fraction of the episode's
    task's ordered subgoals it met; tasks with different subgoal counts weigh each episode alike.
    None when a task has no per-episode subgoals recorded."""
    rs = [results[t] for t in (results if tasks is None else tasks)]
    if not rs or any(r.subgoal_frac is None for r in rs):
        return None
    return float(np.average([r.subgoal_frac for r in rs], weights=[r.n for r in rs]))


def results_to_json(results: Results) -> dict:
    return {v: {t: r.to_json() for t, r in per.items()} for v, per in results.items()}


def results_from_json(d: dict) -> Results:
    return {v: {t: TaskResult.from_json(r) for t, r in per.items()} for v, per in d.items()}
