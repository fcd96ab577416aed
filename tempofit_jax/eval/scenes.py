"""What each evaluated episode's scene hid, recomputed from the evaluation's seeds, and the
outcomes split by it.

A packed evaluation (``EvalConfig.per_episode_seeds``, what ``scripts/evaluate.py`` runs) resets
episode ``e`` of a task from :func:`~tempofit_jax.eval.harness.packed_episode_keys`, whatever
batch row it ran in. Resetting the task's env from the same keys gives back every episode's
start scene, so a stored ``results.json`` can be split by a fact of the scene without running
it again: ``two_in_bin``'s cube count, ``return_to_pad``'s start pad, ``two_drawers``' open
drawer, ``cup_shell_game``'s cube slot, ``button_sequence``'s order. These are the facts a
memoryless policy cannot see once the task has hidden them, so the split shows what the
policy does with each value (a memoryless policy that cannot tell two values apart must trade
one off against the other).
"""

from __future__ import annotations

import numpy as np

from tempofit_jax.eval.results import Results, failure_split
from tempofit_jax.eval.wilson import sign_test, wilson_interval

# the scalar reset fact each memory task hides (``Task.sample``'s info)
SCENE_KEYS = {
    "stove_toggle": None,
    "button_sequence": "instruction",
    "cup_shell_game": "cube_slot",
    "return_to_pad": "start_pad",
    "two_drawers": "drawer",
    "two_in_bin": "n_cubes",
    "two_in_bin_open": "n_cubes",
}


def default_key(task: str) -> str:
    """The hidden fact of ``task`` (:data:`SCENE_KEYS`); raises if it has none to split by."""
    if task not in SCENE_KEYS:
        raise ValueError(f"scene split: unknown task {task!r}; expected one of {sorted(SCENE_KEYS)}")
    if SCENE_KEYS[task] is None:
        raise ValueError(f"scene split: task {task!r} hides no discrete fact of its start scene "
                         "(its ambiguity is in time); pass key= to split by another info field")
    return SCENE_KEYS[task]


def scene_values(env, seed: int, episodes: int, key: str) -> np.ndarray:
    """``info[key]`` of episodes ``0 .. episodes-1`` of ``env``'s task at reset, in a packed
    evaluation with seed base ``seed``. Only the reset's info is computed (under jit the
    rendering is dead code). Raises if ``key`` is not a scalar field of the reset info."""
    import jax

    from tempofit_jax.eval.harness import check_count, packed_episode_keys

    episodes = int(episodes) if isinstance(episodes, np.integer) else episodes  # e.g. a NumPy length
    check_count(episodes, "scene_values: episodes")
    env_keys, _ = packed_episode_keys(int(seed), env.config.task, episodes)
    info = jax.jit(jax.vmap(lambda k: env.reset(k).info))(env_keys)
    if key not in info:
        raise ValueError(f"scene_values: {env.config.task} has no reset info field {key!r}; "
                         f"fields: {sorted(info)}")
    v = np.asarray(info[key])
    if v.shape != (episodes,):
        raise ValueError(f"scene_values: info[{key!r}] of {env.config.task} is not one scalar per "
                         f"episode (shape {v.shape[1:]} each)")
    return v


def _row(k: int, n: int, wins: int | None = None, losses: int | None = None, ends=None) -> dict:
    r = {"n": n, "successes": k, "rate": k / n, "ci95": list(wilson_interval(k, n))}
    if wins is not None:
        r.update(only_this=wins, only_base=losses, p=sign_test(wins, losses))
    if ends is not None:
        r.update(timed_out=ends[0], ended_early=ends[1], early_by_subgoals=ends[2])
    return r


def _ends(r, split, m) -> tuple | None:
    """(timed out, ended early, {subgoals met: ended-early count}) of the episodes in mask ``m``;
    ``split``: ``failure_split(r, limit)``, or None when the limit is unknown."""
    if split is None:
        return None
    out, early = split
    early = early & m
    by = {}
    if r.subgoals:
        g = np.asarray(r.subgoals)[early]
        by = {int(k): int((g == k).sum()) for k in np.unique(g)}
    return int((out & m).sum()), int(early.sum()), by


def split_by_value(results: Results, task: str, values: np.ndarray, base: str | None = None,
                   limit: int | None = None) -> dict:
    """``{variant: {value: {"n", "successes", "rate", "ci95"}}}`` over the episodes of ``task``;
    ``values[e]`` is episode ``e``'s scene fact. With ``base`` (a variant), every other variant's
    rows also carry the paired split against it on the same episodes: ``only_this``,
    ``only_base`` and the two-sided exact sign test ``p``. With ``limit`` (the task's step limit,
    results' ``meta["max_steps"]``) the rows also say how the failures ended: ``timed_out``,
    ``ended_early`` and ``early_by_subgoals`` ({subgoals met: episodes ended early with that
    many}). Raises if a variant has another episode count, or ``base`` is not among the
    variants with the task."""
    values = np.asarray(values)
    succ = {}
    for variant, per in results.items():
        if task not in per:
            continue
        s = np.asarray(per[task].success, bool)
        if s.shape != values.shape:
            raise ValueError(f"split_by_value: {variant}/{task} has {s.size} episodes, the scene "
                             f"values {values.size}")
        succ[variant] = s
    if not succ:
        raise ValueError(f"split_by_value: no variant has task {task!r}")
    if base is not None and base not in succ:
        raise ValueError(f"split_by_value: base variant {base!r} not among {sorted(succ)} for task {task!r}")
    out = {}
    for variant, s in succ.items():
        r = results[variant][task]
        fails = None if limit is None else failure_split(r, limit)
        rows = {}
        for val in np.unique(values):
            m = values == val
            k, n = int(s[m].sum()), int(m.sum())
            ends = _ends(r, fails, m)
            if base is None or variant == base:
                rows[val.item()] = _row(k, n, ends=ends)
            else:
                b = succ[base][m]
                rows[val.item()] = _row(k, n, int((s[m] & ~b).sum()), int((b & ~s[m]).sum()), ends=ends)
        out[variant] = rows
    return out


def pool_splits(splits: list[dict]) -> dict:
    """Sum per-(variant, value) counts over several seed sets' splits (variants in all of them)."""
    if not splits:
        raise ValueError("pool_splits: nothing to pool")
    variants = [v for v in splits[0] if all(v in s for s in splits)]
    out = {}
    for v in variants:
        rows: dict = {}
        for s in splits:
            for val, r in s[v].items():
                acc = rows.setdefault(val, {"k": 0, "n": 0, "w": 0, "l": 0, "paired": True,
                                            "ends": [0, 0, {}], "has_ends": True})
                acc["k"] += r["successes"]
                acc["n"] += r["n"]
                acc["paired"] &= "p" in r
                if acc["paired"]:
                    acc["w"] += r["only_this"]
                    acc["l"] += r["only_base"]
                acc["has_ends"] &= "timed_out" in r
                if acc["has_ends"]:
                    e = acc["ends"]
                    e[0] += r["timed_out"]
                    e[1] += r["ended_early"]
                    for g, c in r["early_by_subgoals"].items():
                        e[2][g] = e[2].get(g, 0) + c
        out[v] = {val: _row(a["k"], a["n"], *((a["w"], a["l"]) if a["paired"] else (None, None)),
                            ends=tuple(a["ends"]) if a["has_ends"] else None)
                  for val, a in sorted(rows.items())}
    return out


def split_table(split: dict, task: str, key: str) -> str:
    """Markdown: one row per value, one column per variant (solved / n, rate, interval, how the
    failures ended and the paired split against the base variant, where the split has them)."""
    variants = list(split)
    values = sorted({val for v in variants for val in split[v]})
    lines = [f"| {task}: {key} | " + " | ".join(f"`{v}`" for v in variants) + " |",
             "|---|" + "---|" * len(variants)]
    for val in values:
        cells = []
        for v in variants:
            r = split[v].get(val)
            if r is None:
                cells.append("–")
                continue
            cell = (f"{r['successes']} / {r['n']} ({100 * r['rate']:.0f} % [{100 * r['ci95'][0]:.0f}, "
                    f"{100 * r['ci95'][1]:.0f}])")
            if "timed_out" in r:
                cell += f"; failed: {r['timed_out']} timed out, {r['ended_early']} ended early"
            if "p" in r:
                cell += f"; +{r['only_this']} / −{r['only_base']} (p = {r['p']:.2g})"
            cells.append(cell)
        lines.append(f"| {val} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def scene_report(results: Results, envs: dict, seed: int, episodes: int, limits: dict | None = None,
                 base: str | None = "memoryless") -> tuple[str, dict]:
    """Every task of ``results`` that hides a discrete fact (:data:`SCENE_KEYS`), split by it:
    (markdown, ``{task: {"key", "split"}}``). ``envs[task]`` recomputes the scenes of the packed
    evaluation with seed base ``seed`` and ``episodes`` episodes per task (:func:`scene_values`);
    ``limits`` ({task: step limit}) adds how the failures ended; ``base`` (when it is a row of
    the task) pairs every other row against it. Tasks without such a fact are left out; ("", {})
    when none is left."""
    tasks = list(dict.fromkeys(t for per in results.values() for t in per))
    blocks, out, paired = [], {}, False
    for task in tasks:
        key = SCENE_KEYS.get(task)
        if key is None:
            continue
        if task not in envs:
            raise ValueError(f"scene_report: no env for task {task!r} (envs: {sorted(envs)})")
        values = scene_values(envs[task], seed, episodes, key)
        has_base = base is not None and task in results.get(base, {})
        paired |= has_base
        split = split_by_value(results, task, values, base=base if has_base else None,
                               limit=None if limits is None else limits.get(task))
        out[task] = {"key": key, "split": split}
        blocks.append(split_table(split, task, key))
    if not blocks:
        return "", {}
    head = ("Successes by what the scene hid (the fact a frame loses once the task hides it), "
            + (f"paired against `{base}` on the same episodes, two-sided exact sign test p." if paired
               else "unpaired."))
    return head + "\n\n" + "\n\n".join(blocks), out
