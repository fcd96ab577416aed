"""Does the memory carry the fact a frame hides? A training-free decoding probe.

``two_in_bin`` shows 3 or 4 cubes at the start; exactly two go into an opaque bin, then "done".
The first policy call at which exactly two used cubes are left outside the bin is the task's
decision, and there the scene looks alike in both counts (3-cube scenes: one cube in, pick the
next; 4-cube scenes: two in, press "done"). Whatever tells the two apart at that call is what
the policy can act on.

This module replays expert episodes (the scripted expert drives; see ``scripts/probe_aliasing.py``)
call by call through the policy's own prefix pass (``Policy.prefix_fn``), once memoryless and
once with TempoFit's memory filled by the episode's earlier calls exactly as a rollout would
fill it (FIFO, write stride, FGTB times, the injection at the memory layers feeding the layers
above). At each decision call (and ``offsets`` calls after it) it keeps, per decoder layer, the
prefix cache's K and V: what the action expert attends to. A linear read-out (ridge, grouped
cross-validation over episodes, its λ picked on the training folds only) then says how well the
hidden count can be decoded from

* ``memoryless``: the frame's own cache (what a single frame tells);
* ``tempofit``: the cache under memory (what the action expert gets with TempoFit);
* ``reach``: the memoryless cache of the oldest frame the memory holds at that call (whether
  the fact was within the memory's reach at all).

If ``reach`` decodes and ``tempofit`` does not beat ``memoryless``, the retrieval / injection
does not bring the fact into the cache; if ``tempofit`` does beat it, the fact is there and the
frozen policy's failure is that it does not read it. The probe also records the action chunks
both policies sample there (same noise) against the expert's.

The RoPE rotation of the cached keys is the same for every frame (the prefix positions do not
change), so it does not change a read-out that only centres and scales globally, as this one does.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from tempofit_jax.config import MEMORYLESS, TempoFitConfig
from tempofit_jax.eval.wilson import wilson_interval

SOURCES = ("memoryless", "tempofit", "reach")
LAMBDAS = (1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0)


# ---------------------------------------------------------------- which calls to probe
@dataclasses.dataclass(frozen=True)
class DecisionCalls:
    """Per probed episode: ``start`` its first frame, ``length`` its frames, ``call`` the
    decision call (index in policy calls, ``replan_every`` steps apart), ``label`` the hidden
    count."""

    start: np.ndarray
    length: np.ndarray
    call: np.ndarray
    label: np.ndarray


def episode_bounds(episode_id) -> tuple[np.ndarray, np.ndarray]:
    """(start, length) of each run of equal ``episode_id`` (frames contiguous, time order)."""
    e = np.asarray(episode_id)
    if e.ndim != 1 or e.size == 0:
        raise ValueError(f"episode_bounds: episode_id must be a non-empty 1-D array, got shape {e.shape}")
    first = np.flatnonzero(np.r_[True, e[1:] != e[:-1]])
    return first, np.diff(np.r_[first, e.size])


def decision_calls(episode_id, step, in_bin, n_cubes, replan_every: int) -> DecisionCalls:
    """The first call of each episode (a frame whose ``step`` is a multiple of ``replan_every``)
    at which ``in_bin == n_cubes - 2``: two used cubes left on the table. Episodes that never
    get there are left out. All arrays are per frame, [N]."""
    if replan_every < 1:
        raise ValueError(f"decision_calls: replan_every must be >= 1, got {replan_every}")
    step, in_bin, n_cubes = (np.asarray(x) for x in (step, in_bin, n_cubes))
    n = np.asarray(episode_id).shape[0]
    for name, x in (("step", step), ("in_bin", in_bin), ("n_cubes", n_cubes)):
        if x.shape != (n,):
            raise ValueError(f"decision_calls: {name} must have shape ({n},) like episode_id, got {x.shape}")
    starts, lengths = episode_bounds(episode_id)
    out = {"start": [], "length": [], "call": [], "label": []}
    for s, ln in zip(starts, lengths):
        if not np.array_equal(step[s:s + ln], np.arange(ln)):
            raise ValueError(f"decision_calls: the episode at frame {s} does not run step 0, 1, ... "
                             f"(got steps {step[s:s + min(ln, 5)]}...); frames must be whole episodes")
        hit = np.flatnonzero((in_bin[s:s + ln] == n_cubes[s] - 2) & (np.arange(ln) % replan_every == 0))
        if hit.size:
            out["start"].append(s)
            out["length"].append(ln)
            out["call"].append(hit[0] // replan_every)
            out["label"].append(int(n_cubes[s]))
    return DecisionCalls(**{k: np.asarray(v, np.int64) for k, v in out.items()})


def frame_index(start, length, call, replan_every: int) -> np.ndarray:
    """Frame index of policy call ``call`` of episodes starting at frame ``start`` [E] with
    ``length`` [E] frames: ``call`` a scalar, [E], or [E, ...] (per episode, trailing axes
    e.g. several calls each); calls past an episode's end give its last frame."""
    call, start, length = np.asarray(call), np.asarray(start), np.asarray(length)
    if call.ndim > 1:
        start, length = (x.reshape(x.shape + (1,) * (call.ndim - 1)) for x in (start, length))
    return start + np.minimum(call * replan_every, length - 1)


def call_frames(calls: DecisionCalls, call, replan_every: int) -> np.ndarray:
    """Frame index of call ``call`` (per episode, [E] or a scalar) of each probed episode; calls
    past an episode's end give its last frame."""
    return frame_index(calls.start, calls.length, call, replan_every)


def reach_call(call, capacity: int, write_every: int) -> np.ndarray:
    """The oldest call a memory of ``capacity`` slots at write stride k holds when call ``call``
    retrieves: the stored calls are 0, k, 2k, ... before ``call``; the last C of them."""
    call = np.asarray(call)
    newest = (call - 1) // write_every * write_every
    return np.maximum(newest - (capacity - 1) * write_every, 0)


def recorded_episodes(env, run, batch: int, n_batches: int, seed: int, policy_state=None):
    """Frames of ``n_batches`` recorded batches (every episode, solved or not) with the task's
    privileged info per frame. ``run``: a jitted ``make_rollout(..., record=True,
    privileged=True)`` (``policy_state`` its state, made per batch by a callable of the batch
    key) or a ``train.demos.make_recorder(..., info=True)`` (``policy_state`` None).

    Returns (parts for ``train.demos.concat_demos``, info {key: [N, ...]}, success bool per
    episode in episode-id order)."""
    from tempofit_jax.train.demos import demos_to_numpy, rollout_record

    parts, success = [], []
    for j in range(n_batches):
        key = jax.random.fold_in(jax.random.key(seed), j)
        if policy_state is None:
            rec = run(key)
        else:
            rec = rollout_record(run(policy_state(key), key), env, info=True)
        success.append(np.asarray(rec["success"]))
        parts.append(demos_to_numpy(rec, 0, j * batch, only_successful=False))
    info = jax.tree.map(lambda *x: np.concatenate(x), *[p.pop("info") for p in parts])
    return parts, info, np.concatenate(success)


# ---------------------------------------------------------------- the linear read-out
def grouped_folds(groups, n_folds: int, seed: int = 0) -> np.ndarray:
    """A fold index per sample; all samples of a group share it (groups shuffled, dealt round)."""
    g = np.asarray(groups)
    uniq = np.unique(g)
    if n_folds < 2 or n_folds > uniq.size:
        raise ValueError(f"grouped_folds: n_folds must lie in [2, {uniq.size} groups], got {n_folds}")
    order = np.random.default_rng(seed).permutation(uniq.size)
    fold_of = np.empty(uniq.size, np.int64)
    fold_of[order] = np.arange(uniq.size) % n_folds
    return fold_of[np.searchsorted(uniq, g)]


def _ridge_predict(x_tr, y_tr, x_te, lam: float) -> np.ndarray:
    """Dual ridge on centred, globally scaled features: scores of x_te (float64)."""
    mu = x_tr.mean(0)
    a, b = x_tr - mu, x_te - mu
    scale = max(np.sqrt(np.mean(a * a)), 1e-12)
    a, b = a / scale, b / scale
    gram = a @ a.T / a.shape[1]
    ym = y_tr.mean()
    alpha = np.linalg.solve(gram + lam * np.eye(gram.shape[0]), y_tr - ym)
    return (b @ a.T / a.shape[1]) @ alpha + ym


def _ridge_predict_gram(gram, tr, te, y_tr, lam: float, d: int) -> np.ndarray:
    """:func:`_ridge_predict` from the linear kernel ``gram = x xᵀ`` of all samples (float64):
    the training mean is removed and the global scale taken in kernel space, so a read-out
    costs O(n²) instead of O(n·d) per fold and λ."""
    g_tt, g_et = gram[np.ix_(tr, tr)], gram[np.ix_(te, tr)]
    r, m = g_tt.mean(1), g_tt.mean()
    k_tt = g_tt - r[:, None] - r[None, :] + m
    k_et = g_et - g_et.mean(1)[:, None] - r[None, :] + m
    norm = max(np.trace(k_tt) / k_tt.shape[0], 1e-24)  # = d · scale², the dual Gram's divisor
    ym = y_tr.mean()
    alpha = np.linalg.solve(k_tt / norm + lam * np.eye(k_tt.shape[0]), y_tr - ym)
    return (k_et / norm) @ alpha + ym


def balanced_accuracy(y, pred) -> float:
    """Mean over the two classes (+1 / -1) of the share predicted right."""
    y, pred = np.asarray(y), np.asarray(pred)
    return float(np.mean([np.mean(pred[y == c] == c) for c in (-1, 1) if np.any(y == c)]))


def decode(x, label, groups, *, n_folds: int = 5, lambdas=LAMBDAS, seed: int = 0) -> dict:
    """Grouped cross-validated ridge read-out of a two-valued ``label`` from features ``x``
    [n, d]. λ is chosen per outer fold by an inner grouped CV on that fold's training samples.
    Returns {"balanced_accuracy", "correct", "n", "ci95" (Wilson, on the pooled correct share),
    "lambdas" chosen per fold}."""
    x = np.asarray(x, np.float64).reshape(len(label), -1)
    lab = np.asarray(label)
    vals = np.unique(lab)
    if vals.size != 2:
        raise ValueError(f"decode: label must take exactly two values, got {vals.tolist()}")
    y = np.where(lab == vals[1], 1.0, -1.0)
    groups = np.asarray(groups)
    gram, d = x @ x.T, x.shape[1]
    folds = grouped_folds(groups, n_folds, seed)
    pred = np.zeros_like(y)
    chosen = []
    for f in range(n_folds):
        tr, te = np.flatnonzero(folds != f), np.flatnonzero(folds == f)
        inner = grouped_folds(groups[tr], min(n_folds, np.unique(groups[tr]).size), seed + 1 + f)
        scores = []
        for lam in lambdas:
            p = np.zeros(tr.size)
            for g in range(inner.max() + 1):
                itr, ite = tr[inner != g], tr[inner == g]
                p[inner == g] = np.sign(_ridge_predict_gram(gram, itr, ite, y[itr], lam, d))
            scores.append(balanced_accuracy(y[tr], p))
        lam = lambdas[int(np.argmax(scores))]
        chosen.append(lam)
        pred[te] = np.sign(_ridge_predict_gram(gram, tr, te, y[tr], lam, d))
    pred[pred == 0] = 1.0
    correct = int(np.sum(pred == y))
    lo, hi = wilson_interval(correct, y.size)
    return {"balanced_accuracy": balanced_accuracy(y, pred), "correct": correct, "n": int(y.size),
            "ci95": [lo, hi], "lambdas": chosen}


# ---------------------------------------------------------------- replaying episodes
def batch_at(bundle, data, frames) -> dict:
    """{"obs", "actions" (the expert's chunk, model space)} of the frames ``frames`` [B]."""
    from tempofit_jax.train.data import gather_frames

    return bundle.adapter.train_batch(gather_frames(data, jnp.asarray(frames), bundle.model.action_horizon))


def replay_features(bundle, data, calls: DecisionCalls, *, tempofit: TempoFitConfig,
                    replan_every: int, offsets: int = 1, layers=None, params=None, seed: int = 0,
                    progress=None) -> dict:
    """Replay each probed episode's calls ``0 .. call + offsets - 1`` through the memory and
    collect, at the decision calls and the ``offsets - 1`` after them, per layer in ``layers``
    (default: all) the prefix cache's K and V for every source in ``SOURCES``, and the action
    chunks both policies sample there from the same noise.

    Returns {"features": {source: float16 [offsets, E, n_layers, P, 2·K·H]}, "actions":
    {"memoryless"/"tempofit": [offsets, E, horizon, A], "expert": same}, "layers", "valid":
    bool [offsets, E] (the episode still runs at that call)}; E episodes, in ``calls`` order.
    """
    from tempofit_jax.policy import make_policy

    if not tempofit.enabled:
        raise ValueError("replay_features: tempofit must be an enabled TempoFitConfig (the memory to probe)")
    if offsets < 1:
        raise ValueError(f"replay_features: offsets must be >= 1, got {offsets}")
    params = jax.tree.map(jnp.asarray, bundle.params if params is None else params)
    model = bundle.model
    layers = tuple(range(model.depth)) if layers is None else tuple(int(l) for l in layers)
    if not layers or min(layers) < 0 or max(layers) >= model.depth:
        raise ValueError(f"replay_features: layers must lie in [0, {model.depth}), got {layers}")
    e = calls.call.size
    if e == 0:
        raise ValueError("replay_features: no decision calls to probe")
    pol_tf = make_policy(model, tempofit, num_steps=model.num_flow_steps)
    pol_ml = make_policy(model, MEMORYLESS, num_steps=model.num_flow_steps)
    lidx = jnp.asarray(layers)

    def feats(cache):  # [B, n_layers, P, 2·K·H]
        k = cache.k[lidx].transpose(1, 0, 2, 3, 4)
        v = cache.v[lidx].transpose(1, 0, 2, 3, 4)
        kv = jnp.concatenate([k, v], axis=-1)
        kv = jnp.where(cache.mask[:, None, :, None, None], kv, 0.0)
        return kv.reshape(kv.shape[:3] + (-1,)).astype(jnp.float16)

    tf_call = jax.jit(pol_tf.prefix_fn)

    def sample(params, pol, cache, noise):
        from tempofit_jax.models import pi0

        return pi0.sample_from_cache(params, pol.prefix_config, cache, noise, num_steps=pol.num_steps)

    @jax.jit
    def probe_tf(params, cache, noise):
        return feats(cache), sample(params, pol_tf, cache, noise)

    def ml_cache(params, obs):
        return pol_ml.prefix_fn(params, pol_ml.init_state(e, jax.random.key(0)), obs)[0]

    @jax.jit
    def probe_ml(params, obs, noise):
        cache = ml_cache(params, obs)
        return feats(cache), sample(params, pol_ml, cache, noise)

    reach_feats = jax.jit(lambda params, obs: feats(ml_cache(params, obs)))

    horizon, adim = model.action_horizon, model.action_dim
    frame_of = lambda c: call_frames(calls, c, replan_every)
    state = pol_tf.init_state(e, jax.random.key(seed))
    n_calls = int(calls.call.max()) + offsets
    out_f, out_a = {}, {}
    for c in range(n_calls):
        obs = batch_at(bundle, data, frame_of(np.full(e, c)))["obs"]
        cache, state = tf_call(params, state, obs)
        at = [np.flatnonzero(calls.call + o == c) for o in range(offsets)]
        if any(r.size for r in at):
            noise = jax.random.normal(jax.random.fold_in(jax.random.key(seed), c), (e, horizon, adim), jnp.float32)
            got = dict(zip(("tempofit", "memoryless"), (probe_tf(params, cache, noise), probe_ml(params, obs, noise))))
            for s, (f, a) in got.items():
                f, a = np.asarray(f), np.asarray(a)
                if s not in out_f:
                    out_f[s] = np.zeros((offsets,) + f.shape, f.dtype)
                    out_a[s] = np.zeros((offsets,) + a.shape, a.dtype)
                for o, rows in enumerate(at):
                    out_f[s][o, rows], out_a[s][o, rows] = f[rows], a[rows]
        if progress is not None:
            progress(1)
    valid = np.zeros((offsets, e), bool)
    reach, expert = [], []
    for o in range(offsets):
        at = calls.call + o
        valid[o] = at * replan_every < calls.length
        expert.append(np.asarray(batch_at(bundle, data, frame_of(at))["actions"]))
        r = reach_call(at, tempofit.capacity, tempofit.write_every)
        reach.append(np.asarray(reach_feats(params, batch_at(bundle, data, frame_of(r))["obs"])))
    out_f["reach"], out_a["expert"] = np.stack(reach), np.stack(expert)
    return {"features": out_f, "actions": out_a, "layers": layers, "valid": valid}


def input_features(data, calls: DecisionCalls, *, replan_every: int, offsets: int) -> dict:
    """The raw inputs at the probed calls: {"camera:<name>": uint8 pixels [offsets, E, H·W·3],
    "proprio": [offsets, E, Ds]}, to read the count from what the policy is given before any
    layer (``alias_report(..., inputs=...)``)."""
    out = {f"camera:{c}": [] for c in data.images}
    out["proprio"] = []
    for o in range(offsets):
        f = call_frames(calls, calls.call + o, replan_every)
        for c, im in data.images.items():
            x = np.asarray(im[f])
            out[f"camera:{c}"].append(x.reshape(x.shape[0], -1))
        out["proprio"].append(np.asarray(data.state[f]))
    return {k: np.stack(v) for k, v in out.items()}


def chunk_cosine(a, b) -> np.ndarray:
    """Cosine between two action chunks' position parts (all but the last, gripper, dimension),
    flattened over the horizon: [..., H, A] x2 -> [...]."""
    a = np.asarray(a, np.float64)[..., :-1].reshape(np.shape(a)[:-2] + (-1,))
    b = np.asarray(b, np.float64)[..., :-1].reshape(np.shape(b)[:-2] + (-1,))
    return np.sum(a * b, -1) / np.maximum(np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), 1e-12)


def alias_report(replay: dict, calls: DecisionCalls, *, n_folds: int = 5, seed: int = 0,
                 agreement: bool = True, inputs: dict | None = None) -> dict:
    """Decoding accuracy per offset, source and layer, and (``agreement``: the replayed actions
    are the expert's) the policies' agreement with the expert per offset and label; with
    ``inputs`` (:func:`input_features`) also per raw input. Offsets where fewer than ``2 · n_folds`` episodes still run,
    or a label has under ``n_folds`` of them, are skipped."""
    feats, acts, valid = replay["features"], replay["actions"], replay["valid"]
    out = {"layers": list(replay["layers"]), "offsets": []}
    for o in range(valid.shape[0]):
        m = valid[o]
        lab = calls.label[m]
        counts = {int(v): int(np.sum(lab == v)) for v in np.unique(lab)}
        row = {"offset": o, "episodes": int(m.sum()), "labels": counts, "decode": {}, "agreement": {},
               "inputs": {}}
        if len(counts) == 2 and min(counts.values()) >= n_folds:
            groups = np.flatnonzero(m)
            for name, x in (inputs or {}).items():
                row["inputs"][name] = decode(x[o][m], lab, groups, n_folds=n_folds, seed=seed)
            for s in SOURCES:
                row["decode"][s] = {int(l): decode(feats[s][o][m][:, li], lab, groups, n_folds=n_folds, seed=seed)
                                    for li, l in enumerate(replay["layers"])}
        for s in ("memoryless", "tempofit") if agreement else ():
            cos = chunk_cosine(acts[s][o][m], acts["expert"][o][m])
            row["agreement"][s] = {int(v): float(np.median(cos[lab == v])) for v in counts}
        out["offsets"].append(row)
    return out


def markdown(report: dict) -> str:
    """A table per offset: a row per layer, the three sources' balanced accuracies."""
    lines = []
    for row in report["offsets"]:
        lines.append(f"**offset {row['offset']}** (calls after the decision; {row['episodes']} episodes, "
                     f"counts {row['labels']})")
        lines.append("")
        if row["decode"]:
            lines += ["| layer | " + " | ".join(SOURCES) + " |", "|---|" + "---|" * len(SOURCES)]
            for l in report["layers"]:
                cells = []
                for s in SOURCES:
                    d = row["decode"][s][int(l)]
                    cells.append(f"{d['balanced_accuracy']:.2f} ({d['correct']}/{d['n']})")
                lines.append(f"| {l} | " + " | ".join(cells) + " |")
            lines.append("")
        if row["inputs"]:
            lines += ["inputs: " + ", ".join(f"{k} {d['balanced_accuracy']:.2f}" for k, d in row["inputs"].items()), ""]
        if row["agreement"]:
            agree = "; ".join(f"{s}: " + ", ".join(f"{v} cubes {c:.2f}" for v, c in sorted(a.items()))
                              for s, a in row["agreement"].items())
            lines += [f"median cosine with the expert's chunk: {agree}", ""]
    return "\n".join(lines)
