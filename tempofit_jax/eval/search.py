"""Training-free search over memory layers, what the loading writes into, β and the memory span
(the paper's "automatic layer discovery").

Coordinate search on *validation* episodes (``EvalConfig.seed = VAL_SEED``): first the layer
subset (contiguous windows of the decoder, plus the halves and the default) with the base β
and C, then the loading's side with the chosen layers (``TempoFitConfig.load``: keys and values
as the paper, values only, keys only), then β, then the span: every capacity C times every
write stride k (``TempoFitConfig.write_every``; C slots then span C·k policy calls). The choice
is then reported on the disjoint *test* episodes next to memoryless and the hand-picked default
-- the search never sees a test episode.

The load stage is there since session 41: on the stove toggle's closed loop, loading the
history into the top layers' values alone solved 551 against memoryless's 485 of 1,152 scenes
(p = 0.0011), and the values carry the plan's steer where keys alone carry none (session 38). A
base with concatenation writes nothing into the current K/V, so it has no side to choose and
skips the stage. Coordinate-wise, the layers are chosen under the start's side: a window that
helps only with values loading (the stove's 9-11) may lose the layer stage under keys and
values and never reach the load stage. ``joint_load=True`` (``--search-joint-load``) tries every
window with every side in the layer stage instead (three times its rows, still one rollout per
task packed) and skips the separate load stage.

The stride is searched with C since session 17: on ``two_in_bin`` a memory that spans the task
(C = 32, k = 4) was the first setting to move the memory task, and the paper's C sweep at k = 1
never reaches that far (C = 32 at K = 2 spans 64 control steps).

The score of a config (``score``):

* ``"subgoals"`` (the default): the mean fraction of the ordered subgoals met, over every
  validation episode of every task; ties go to the higher pooled success, then the shorter mean
  episode. A success meets every subgoal, so this ranks full successes first as well, but it also
  counts how far failed episodes got: a base policy that succeeds in a few percent of episodes
  gives the success score a handful of events to choose on, and the graded score one per
  episode and subgoal.
* ``"success"``: pooled success over the validation episodes; ties go to the shorter mean
  episode.
* ``"decision"``: the share of validation episodes that chose right at the task's memory
  decision (``Task.decision``; wrong and never decided both count 0); ties go to the graded
  score, then success, then the shorter episode. It is the memory's own readout: the choice the
  frame alone cannot make. Session 42 measured why it is worth having. On the stove toggle from
  the handover, over 2,688 scenes, the right choices split +507 / -269 (p = 1e-17) where the
  successes split +545 / -369 (p = 6e-9): the paired choice sees the same memory on fewer
  validation episodes, since the reach and press after the decision add noise to the success. It
  measures the choice, not what the policy makes of it: loading without norm preservation chose
  right more often (+84 / -55) and solved no more (+84 / -81). Run it from ``--handover``, so that
  every episode reaches the decision, and read the test rows' successes.

Remaining ties go to the earlier candidate, so the start wins a tie (the layer stage runs the
start's own layers first, whether or not they are among the windows).

**The gate** (``gate=α``, ``--search-gate``): by default each stage takes its best-scoring
candidate, however small its lead. On a small validation budget that choice is mostly noise
(session 18: 8 layer windows on 12 scenes spread over 3 subgoal events of 36, and the window
chosen lost on the test scenes to the one it replaced). With a gate, the stage's best candidate
replaces the incumbent (the start in the layer stage, the previous stage's choice after it)
only if it beats the incumbent *paired on the same validation episodes*: more episodes better
than worse (by subgoals met, by success with ``score="success"``, by the right choice with
``score="decision"``), with a two-sided exact sign test p ≤ α / m, m the stage's challengers
(Bonferroni: the chance that noise alone moves a stage is at most α). Every trial keeps its per-episode scores (``Trial.per_episode``, in
``search.json``), so any gate can be applied to a finished search afterwards.

**Confirmation** (``confirm=True``, ``--search-confirm``, with a gate): the Bonferroni split asks a
lot of a stage with many challengers (32 rows: p ≤ 0.003 at α 0.1), and the stage's best is
chosen on the very episodes that test it. With confirmation the stage's best candidate (by the
score, on the validation episodes) is instead tested once, against the incumbent, on episodes
it was not chosen on: a fresh confirmation set per stage (seed bases from ``CONFIRM_SEED`` on,
never the validation or the test seeds). It replaces the incumbent only if it is better there
in more episodes than worse, sign test p ≤ α (one test, so no split). Selection and test use
disjoint episodes, so the chance that noise alone moves a stage is still at most α, while a
real lead needs far fewer episodes to show. Session 44's stove search is the case: its best
challengers led the default by +22 / −8 (p = 0.016) where the split needed 0.004. The cost is
two rows per stage on the confirmation episodes (the incumbent and the challenger, packed on
the stage's superset); the confirmation trials go into ``search.json`` as stage
``"<stage>:confirm"`` with their seed base.

Packed (``pack=True``), the candidates run as rows of compiled superset rollouts
(``MemoryKnobs``). ``superset_mode`` says which:

* ``"one"`` (the default): one superset for the whole search (all layers, the largest C), so
  the search costs one compile per task; but every row then pays for memory at every layer and
  the largest C, whatever it uses (on a 2-core CPU a 12-layer C = 32 row costs about three
  times a 3-layer one).
* ``"layers"``: one superset per stage and distinct layer set, each as small as its rows allow
  (their layers, their largest C). The layer stage then compiles once per window and task, the
  β and span stages once per task; no row computes memory at a layer it does not use. This is
  the cheaper choice where a row costs more than a compile (a CPU, many episodes).

Both give every candidate the same per-episode seeds, so they choose alike; only the cost
differs.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from tempofit_jax.config import TempoFitConfig, default_memory_layers
from tempofit_jax.eval.harness import EvalConfig, VAL_SEED, evaluate
from tempofit_jax.eval.results import pooled, pooled_subgoal_frac
from tempofit_jax.eval.variants import BETAS, CAPACITIES
from tempofit_jax.eval.wilson import sign_test
from tempofit_jax.memory.knobs import superset_config

WRITE_STRIDES = (1, 2, 4)  # the strides the span stage tries with every capacity
LOADS = ("kv", "v", "k")  # the sides the load stage tries (TempoFitConfig.load; "kv" = the paper)
SUPERSET_MODES = ("one", "layers")  # see the module docstring
CONFIRM_SEED = 30_000  # the first seed base of the confirmation sets (module docstring)


def layer_windows(depth: int, widths=(2, 3, 4), stride: int = 2) -> list[tuple[int, ...]]:
    """Candidate layer subsets: the default first, then contiguous windows of the given widths
    starting every ``stride`` layers and always the window that ends at the top layer, then the
    lower and upper halves (no duplicates). The top window is there since session 41: at depth
    12, width 3 and stride 2 the windows stopped at 8-10, and the memory that lifted the stove
    sits at 9-11."""
    cands = [default_memory_layers(depth)]
    for w in widths:
        starts = list(range(0, depth - w + 1, stride))
        if depth - w >= 0 and depth - w not in starts:
            starts.append(depth - w)
        for s in starts:
            cands.append(tuple(range(s, s + w)))
    cands += [tuple(range(depth // 2)), tuple(range(depth // 2, depth))]
    out = []
    for c in cands:
        if c not in out:
            out.append(c)
    return out


@dataclasses.dataclass(frozen=True)
class Trial:
    stage: str
    config: TempoFitConfig
    rate: float
    mean_length: float
    n: int
    subgoal_frac: float | None = None
    # the per-episode score the gate pairs (fraction of subgoals met, 1 / 0 success, or 1 / 0 right
    # at the memory decision), the episodes of every task in task order
    per_episode: tuple[float, ...] = ()
    right_frac: float | None = None  # share of episodes right at the memory decision (None: not recorded)
    seed: int | None = None  # the seed base its episodes came from (None: the validation seeds)


@dataclasses.dataclass(frozen=True)
class SearchResult:
    chosen: TempoFitConfig
    trials: tuple[Trial, ...]
    score: str  # "subgoals", "success" or "decision": what chose it (SCORES)
    base: TempoFitConfig  # where the search started (its layers resolved)
    gate: float | None = None  # the sign-test level a stage's change had to pass (None: argmax)
    confirm: bool = False  # the gate was applied on fresh confirmation episodes (module docstring)

    @property
    def candidates(self) -> int:
        """Configs tried on the validation episodes (confirmation re-runs not counted)."""
        return len({t.config for t in self.trials if not t.stage.endswith(":confirm")})

    def to_json(self) -> dict:
        return {"chosen": dataclasses.asdict(self.chosen), "score": self.score,
                "base": dataclasses.asdict(self.base), "gate": self.gate, "confirm": self.confirm,
                "trials": [{"stage": t.stage, "config": dataclasses.asdict(t.config), "rate": t.rate,
                            "subgoal_frac": t.subgoal_frac, "right_frac": t.right_frac,
                            "mean_length": t.mean_length, "episodes": t.n,
                            "per_episode": list(t.per_episode),
                            **({} if t.seed is None else {"seed": t.seed})}
                           for t in self.trials]}


SCORES = ("subgoals", "success", "decision")


def _rank_key(score: str):
    if score == "success":
        return lambda t: (-t.rate, t.mean_length)
    if score == "decision":
        return lambda t: (-t.right_frac, -(t.subgoal_frac or 0.0), -t.rate, t.mean_length)
    return lambda t: (-t.subgoal_frac, -t.rate, t.mean_length)


def _best(trials: list[Trial], score: str) -> Trial:
    # sorted() is stable -> the earliest candidate wins exact ties
    return sorted(trials, key=_rank_key(score))[0]


def paired_gain(challenger: Trial, incumbent: Trial) -> tuple[int, int, float]:
    """(episodes better, episodes worse, two-sided sign-test p) of ``challenger`` against
    ``incumbent`` on the same validation episodes (``Trial.per_episode``)."""
    a, b = challenger.per_episode, incumbent.per_episode
    if len(a) != len(b) or not a:
        raise ValueError(f"paired_gain: the trials must hold per-episode scores of the same episodes, "
                         f"got {len(a)} and {len(b)}")
    wins = sum(x > y for x, y in zip(a, b))
    losses = sum(x < y for x, y in zip(a, b))
    return wins, losses, sign_test(wins, losses)


def gated_choice(trials: list[Trial], incumbent: Trial, score: str, gate: float | None) -> Trial:
    """The stage's choice among ``trials`` (the incumbent among them): the best by ``score``;
    with ``gate``, only if it beats ``incumbent`` paired with p ≤ gate / (challengers)."""
    best = _best(trials, score)
    if gate is None or best.config == incumbent.config:
        return best
    m = len({t.config for t in trials} - {incumbent.config})
    wins, losses, p = paired_gain(best, incumbent)
    return best if wins > losses and p <= gate / m else incumbent


def confirm_seeds(n: int, avoid) -> list[int]:
    """``n`` confirmation seed bases, from ``CONFIRM_SEED`` up, skipping the validation seed base
    and every base in ``avoid`` (the run's test seed)."""
    taken = {VAL_SEED, *avoid}
    out, s = [], CONFIRM_SEED
    while len(out) < n:
        if s not in taken:
            out.append(s)
        s += 1
    return out


def confirmed(challenger: Trial, incumbent: Trial, gate: float) -> bool:
    """Whether ``challenger`` beats ``incumbent`` on the confirmation episodes both ran: more
    episodes better than worse, sign test p ≤ ``gate`` (one test: no split)."""
    wins, losses, p = paired_gain(challenger, incumbent)
    return wins > losses and p <= gate


def check_gate(gate, where: str) -> None:
    """A gate is None or a float in (0, 1)."""
    if gate is not None and (isinstance(gate, bool) or not isinstance(gate, (int, float)) or not 0 < gate < 1):
        raise ValueError(f"{where}: gate must be None or a number in (0, 1), got {gate!r}")


def search_superset(base: TempoFitConfig, depth: int, capacities=CAPACITIES) -> TempoFitConfig:
    """One compiled superset for every candidate of :func:`search` (all layers, the largest C):
    with ``pack=True`` the whole search costs one compile per task."""
    return superset_config([dataclasses.replace(base, layers=tuple(range(depth)),
                                                capacity=max((base.capacity, *capacities)))], depth)


def check_write_strides(write_strides, where: str) -> None:
    """Every stride of the span stage must be an int >= 1."""
    if any(isinstance(k, bool) or not isinstance(k, int) or k < 1 for k in write_strides):
        raise ValueError(f"{where}: write_strides must be ints >= 1, got {tuple(write_strides)}")


def check_loads(loads, where: str) -> None:
    """Every side of the load stage must be one of ``LOADS``, each at most once."""
    loads = tuple(loads)
    if not all(isinstance(l, str) and l in LOADS for l in loads) or len(set(loads)) != len(loads):
        raise ValueError(f"{where}: loads must be distinct values among {LOADS}, got {loads}")


def beta_candidates(cur: TempoFitConfig, betas) -> list[TempoFitConfig]:
    """The β stage's rows: the incumbent, then each β with the bias on (β 0 = no bias). From an
    incumbent without FGTB (e.g. a base with ``fgtb=False``) a β candidate turns the bias on, so
    the stage still tries every β instead of one config under several names; a candidate that
    applies the incumbent's own recency prior (``TempoFitConfig.effective_beta``) is left out."""
    rows = [dataclasses.replace(cur, beta=float(b), fgtb=True) for b in betas]
    return list(dict.fromkeys([cur] + [c for c in rows if c.effective_beta != cur.effective_beta]))


def search(bundle, cfg: EvalConfig, *, base: TempoFitConfig | None = None, layer_candidates=None,
           betas=BETAS, capacities=CAPACITIES, write_strides=WRITE_STRIDES, loads=LOADS,
           envs: dict | None = None, progress=None,
           evaluate_fn=evaluate, runners=None, pack: bool = False,
           superset: TempoFitConfig | None = None, score: str = "subgoals",
           superset_mode: str = "one", gate: float | None = None, joint_load: bool = False,
           confirm: bool = False) -> SearchResult:
    """Coordinate search on validation episodes; see the module docstring.

    ``cfg.seed`` is replaced by ``VAL_SEED`` (validation episodes), so the test set is never
    searched whatever ``cfg`` says. ``evaluate_fn`` is the harness's :func:`evaluate` (injectable
    for the search's own tests); ``runners`` (a ``RunnerCache``) is passed on to it.
    ``pack``: evaluate each stage's candidates together as rows of superset rollouts:
    ``superset_mode="one"`` one for the whole search (``superset``, default
    :func:`search_superset`), ``"layers"`` one per stage and layer set (module docstring).
    ``score``: ``"subgoals"``, ``"success"`` or ``"decision"`` (module docstring).
    ``write_strides``: the strides k of the span stage, each tried with every capacity (``(1,)``:
    the paper's C sweep only). Strides are knobs, so a packed stage is still one rollout per task.
    ``loads``: the sides of the load stage (``LOADS``; ``("kv",)`` or ``()``: the paper's loading
    only, no load stage). Loads are knobs too. ``joint_load``: try them with every window in the
    layer stage instead (module docstring).
    ``gate``: None (each stage takes its best candidate) or α: a stage changes the config only
    on paired evidence (module docstring). ``confirm``: that evidence comes from fresh
    confirmation episodes, one test per stage (module docstring; needs a gate).
    """
    if score not in SCORES:
        raise ValueError(f"search: score must be one of {SCORES}, got {score!r}")
    check_write_strides(write_strides, "search")
    check_loads(loads, "search")
    check_gate(gate, "search")
    if confirm and gate is None:
        raise ValueError("search: confirm=True tests a stage's best candidate at the gate's level on fresh "
                         "episodes; give gate=α too")
    if superset_mode not in SUPERSET_MODES:
        raise ValueError(f"search: superset_mode must be one of {SUPERSET_MODES}, got {superset_mode!r}")
    if superset is not None and superset_mode != "one":
        raise ValueError(f"search: a given superset is shared by the whole search (superset_mode='one'), "
                         f"got superset_mode={superset_mode!r}")
    stage_seeds = iter(confirm_seeds(4, avoid=(cfg.seed,)))  # at most 4 stages; never the test seed
    if cfg.seed != VAL_SEED:
        cfg = dataclasses.replace(cfg, seed=VAL_SEED)
    base = TempoFitConfig() if base is None else base
    depth = bundle.model.depth
    layer_candidates = layer_windows(depth) if layer_candidates is None else list(layer_candidates)
    envs = {t: bundle.make_env(t) for t in cfg.tasks} if envs is None else envs
    trials: list[Trial] = []
    cache: dict[TempoFitConfig, Trial] = {}

    sup = (superset or search_superset(base, depth, capacities)) if pack and superset_mode == "one" else None

    def trial(stage, c, res, seed=None):
        p = pooled(res)
        frac = pooled_subgoal_frac(res)
        if score == "subgoals" and frac is None:
            missing = [t for t, r in res.items() if not r.subgoals]
            raise ValueError(f"search(score='subgoals'): the evaluation of {c} recorded no per-episode "
                             f"subgoals for task(s) {missing}; use score='success'")
        undecided = [t for t, r in res.items() if not r.decision]
        if score == "decision" and undecided:
            raise ValueError(f"search(score='decision'): the evaluation of {c} recorded no per-episode "
                             f"memory decisions for task(s) {undecided} (a task without Task.decision); "
                             f"use score='subgoals' or 'success'")
        right_ep = None if undecided else tuple(float(d == 1) for r in res.values() for d in r.decision)
        right = None if right_ep is None else float(np.mean(right_ep))
        if score == "subgoals":
            per_ep = tuple(g / r.n_subgoals for r in res.values() for g in r.subgoals)
        elif score == "decision":
            per_ep = right_ep
        else:
            per_ep = tuple(float(x) for r in res.values() for x in r.success)
        t = Trial(stage, c, p.rate, p.mean_length, p.n, frac, per_ep, right, seed)
        trials.append(t)
        if progress is not None:
            graded = ("" if frac is None else f", subgoals {frac:.3f}") + ("" if right is None else f", right {right:.3f}")
            stride = "" if c.write_every == 1 else f" k={c.write_every}"
            side = "" if c.load == "kv" else f" load={c.load}"
            progress(f"{stage}: {c.layers}{side} β={c.beta:g} C={c.capacity}{stride} -> "
                     f"{100 * p.rate:.1f}%{graded}")
        return t

    def record(stage, c, res):
        cache[c] = trial(stage, c, res)

    def evaluate_group(g, ecfg, on_result):
        """Evaluate configs ``g`` on the episodes of ``ecfg``; ``on_result(c, results)`` for each,
        as each rollout finishes (packed: one superset for the search, or one per layer set)."""
        if not (pack and g):
            for c in g:
                on_result(c, evaluate_fn(bundle, {"cand": c}, ecfg, envs=envs, runners=runners)["cand"])
            return
        if superset_mode == "one":
            groups = [(sup, g)]
        else:  # one superset per layer set, as small as its rows allow
            by_layers: dict[tuple[int, ...], list[TempoFitConfig]] = {}
            for c in g:
                by_layers.setdefault(c.resolved_layers(depth), []).append(c)
            groups = [(superset_config(part, depth), part) for part in by_layers.values()]
        for sup_g, part in groups:
            res = evaluate_fn(bundle, {f"cand{i}": c for i, c in enumerate(part)}, ecfg, envs=envs,
                              runners=runners, pack=True, superset=sup_g)
            for i, c in enumerate(part):
                on_result(c, res[f"cand{i}"])

    def run_stage(stage, configs, incumbent):
        evaluate_group(list(dict.fromkeys(c for c in configs if c not in cache)), cfg,
                       lambda c, r: record(stage, c, r))
        if not confirm:
            return gated_choice([cache[c] for c in configs], cache[incumbent], score, gate).config
        best = _best([cache[c] for c in configs], score)
        if best.config == incumbent:
            return incumbent
        seed = next(stage_seeds)  # a fresh set for this stage's one test
        got = {}
        evaluate_group([incumbent, best.config], dataclasses.replace(cfg, seed=seed),
                       lambda c, r: got.__setitem__(c, trial(f"{stage}:confirm", c, r, seed)))
        return best.config if confirmed(got[best.config], got[incumbent], gate) else incumbent

    cur = start = dataclasses.replace(base, layers=base.resolved_layers(depth))
    # the start's own layers first: the incumbent of the layer stage, and the winner of ties
    sides = list(dict.fromkeys((start.load, *loads))) if start.injection != "concat" else [start.load]
    if joint_load:  # every window with every side (concatenation has no side to choose)
        windows = [dataclasses.replace(start, layers=l, load=d) for l in layer_candidates for d in sides]
    else:
        windows = [dataclasses.replace(start, layers=l) for l in layer_candidates]
    cur = run_stage("layers", [start] + windows, start)
    if not joint_load and len(sides) > 1:
        cur = run_stage("load", [dataclasses.replace(cur, load=l) for l in sides], cur)
    cur = run_stage("beta", beta_candidates(cur, betas), cur)
    spans = [(cur.capacity, cur.write_every)] + [(c, k) for k in write_strides for c in capacities]
    cur = run_stage("span", [dataclasses.replace(cur, capacity=c, write_every=k) for c, k in spans], cur)
    return SearchResult(cur, tuple(trials), score, start, gate, confirm)
