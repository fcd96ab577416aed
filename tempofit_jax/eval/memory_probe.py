"""How strongly does TempoFit change a policy's keys and values? A training-free diagnostic.

On frames of expert episodes, for every layer of the model, this computes what the TempoFit
hook would do at that layer if the previous ``capacity`` policy calls (``stride`` control
steps apart, the rollout's replanning period) were in memory: the paper's key-to-key
retrieval with the Frame-Gap Temporal Bias, then the (norm-preserving) residual load. Per
layer it reports, averaged over the valid prefix tokens of the probed frames:

* ``eff_tokens``: ``exp(entropy)`` of a token's retrieval weights over the ``C·S`` history
  tokens (1 = one token retrieved; ``C·S_valid`` = uniform), and ``eff_frac`` that number over
  the valid history tokens;
* ``w_same_token``: retrieval weight on the same token index (same patch / prompt position) in
  the history frames; ``w_newest``: weight on the newest history frame (the recency prior's
  share; ``1/C`` is uniform in time);
* ``cos_k_ctx``: cosine between a key and its retrieved context ``K_ctx``;
* ``dk_inject``, ``dv_inject``: ``‖K~ − K‖ / ‖K‖`` (and for V), the change the injection makes;
* ``dk_frame``, ``dv_frame``: ``‖K_t − K_{t−stride}‖ / ‖K_t‖`` at the same token, how much the
  frame's own keys move between two policy calls: the natural scale to compare the injection to.

The hook's own functions (``memory.retrieval``, ``memory.injection``) do the work, on the
pre-RoPE projections captured by a pass-through hook, so what is measured is what a rollout
would inject into a memory holding those frames.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from tempofit_jax.config import TempoFitConfig
from tempofit_jax.memory import injection, retrieval
from tempofit_jax.models.gemma import HookResult
from tempofit_jax.models import pi0
from tempofit_jax.train.data import FrameData, gather_frames

METRICS = ("eff_tokens", "eff_frac", "w_same_token", "w_newest", "cos_k_ctx",
           "dk_inject", "dv_inject", "dk_frame", "dv_frame")


@dataclasses.dataclass(frozen=True)
class _Capture:
    """A pass-through KV hook that records every layer's pre-RoPE K and V."""

    layers: tuple[int, ...]

    def __call__(self, layer, q, k, v, mask, positions):
        return HookResult(k=k, v=v, aux=(k, v))


def probe_windows(data: FrameData, task: int, capacity: int, stride: int, n: int) -> np.ndarray:
    """[n', C+1] frame indices: a current frame, then its C predecessors ``stride`` steps apart
    (newest first), all in one episode of ``task``; up to ``n`` windows evenly spread."""
    if capacity < 1 or stride < 1 or n < 1:
        raise ValueError(f"probe_windows: capacity, stride, n must be >= 1, got {capacity}, {stride}, {n}")
    ends = np.asarray(data.episode_end)
    task_of = np.asarray(data.task)
    idx = np.arange(ends.size)
    # start of each frame's episode: the last frame at or before it where episode_end changes
    first = np.r_[True, ends[1:] != ends[:-1]]
    starts = np.maximum.accumulate(np.where(first, idx, 0))
    ok = (task_of == task) & (idx - capacity * stride >= starts)
    cand = idx[ok]
    if cand.size == 0:
        return np.zeros((0, capacity + 1), np.int64)
    pick = cand[np.unique(np.linspace(0, cand.size - 1, min(n, cand.size)).round().astype(int))]
    return pick[:, None] - stride * np.arange(capacity + 1)[None, :]


def _capture_fn(bundle):
    model = bundle.model
    hook = _Capture(tuple(range(model.depth)))

    @jax.jit
    def capture(params, obs):
        cache, _, aux = pi0.prefix_pass(params, model, obs, kv_hook=hook)
        k = jnp.stack([aux[l][0] for l in hook.layers])  # [L,B,S,K,H]
        v = jnp.stack([aux[l][1] for l in hook.layers])
        return k.astype(jnp.float32), v.astype(jnp.float32), cache.mask

    return capture


def inject_window(cur_k, cur_v, cur_m, hist_k, hist_v, hist_m, t, tau, tf: TempoFitConfig):
    """What the hook does at one layer, window by window: key-to-key retrieval over the history
    (with FGTB when ``tf.fgtb``), then the residual load (norm-preserving for
    ``"residual_norm"``). cur_k, cur_v: [W, S, K, H], cur_m: [W, S]; hist_*: [W, C, S, ...]
    (newest slot first); t: [W] the current call's index, tau: [W, C] the slots' call indices.
    Returns (K~, V~, K_ctx, weights [W, K, S, C, S], applied-token mask [W, S])."""
    s, kh = cur_k.shape[1], cur_k.shape[2]
    bias = None
    if tf.fgtb:
        bias = retrieval.fgtb_bias(t, tau, retrieval.alibi_slopes(kh), tf.beta, tf.resolved_alpha_s(s))
    # kk_retrieve's two steps, so the weights it reads out with are the ones measured
    w_g = retrieval.retrieval_weights(cur_k[:, :, :, None, :], hist_k, hist_m, bias)  # [W,K,1,S,C,S]
    k_ctx, v_ctx = retrieval._read_out(w_g, hist_k, hist_v, cur_k.dtype)
    has = jnp.any(hist_m, axis=(1, 2))
    apply = injection.injection_mask(cur_m, has)
    norm = tf.injection == "residual_norm"
    k_new = injection.residual_load(cur_k, k_ctx, apply, preserve_norm=norm, epsilon=tf.epsilon)
    v_new = injection.residual_load(cur_v, v_ctx, apply, preserve_norm=norm, epsilon=tf.epsilon)
    return k_new, v_new, k_ctx, w_g[:, :, 0], apply


def _window_stats(k, v, mask, tf: TempoFitConfig):
    """Metrics for one layer over windows. k, v: [W, C+1, S, K, H] (index 0 = current frame,
    then newest to oldest history), mask: [W, C+1, S]."""
    w_, c1, s, kh, h = k.shape
    c = c1 - 1
    cur_k, cur_v, cur_m = k[:, 0], v[:, 0], mask[:, 0]
    hist_k, hist_v, hist_m = k[:, 1:], v[:, 1:], mask[:, 1:]
    # times in policy calls, as the memory counts them: now t = C·k, history slot j holds the
    # stored frame t - k·(1 + j) (k = write_every; the current call is a storing one)
    kw = tf.write_every
    t = jnp.full((w_,), c * kw, jnp.int32)
    tau = jnp.broadcast_to(kw * jnp.arange(c - 1, -1, -1, dtype=jnp.int32)[None], (w_, c))
    k_new, v_new, k_ctx, wts, apply = inject_window(cur_k, cur_v, cur_m, hist_k, hist_v, hist_m, t, tau, tf)

    ent = -jnp.sum(jnp.where(wts > 0, wts * jnp.log(jnp.where(wts > 0, wts, 1.0)), 0.0), axis=(-2, -1))
    eff = jnp.exp(ent)  # [W,K,S]
    n_valid_hist = jnp.sum(hist_m, axis=(1, 2)).astype(jnp.float32)  # [W]
    same = jnp.einsum("wkscs->wks", wts)  # weight on the same token index, summed over frames
    newest = jnp.sum(wts[..., 0, :], axis=-1)

    def rel(a, b):  # per (window, token, head): ‖a − b‖ / ‖b‖
        return jnp.linalg.norm(a - b, axis=-1) / jnp.maximum(jnp.linalg.norm(b, axis=-1), 1e-12)

    cos = jnp.sum(cur_k * k_ctx, -1) / jnp.maximum(
        jnp.linalg.norm(cur_k, axis=-1) * jnp.linalg.norm(k_ctx, axis=-1), 1e-12)
    both = cur_m & hist_m[:, 0]  # the token valid now and one call ago
    per_tok = {  # [W,S,K] or [W,K,S] -> averaged over heads, then over valid tokens
        "eff_tokens": eff.transpose(0, 2, 1),
        "eff_frac": (eff / jnp.maximum(n_valid_hist, 1.0)[:, None, None]).transpose(0, 2, 1),
        "w_same_token": same.transpose(0, 2, 1),
        "w_newest": newest.transpose(0, 2, 1),
        "cos_k_ctx": cos,
        "dk_inject": rel(k_new, cur_k),
        "dv_inject": rel(v_new, cur_v),
        "dk_frame": rel(hist_k[:, 0], cur_k),
        "dv_frame": rel(hist_v[:, 0], cur_v),
    }
    out = {}
    for name, x in per_tok.items():
        m = (both if name.endswith("_frame") else apply)[:, :, None]
        m = jnp.broadcast_to(m, x.shape)
        out[name] = jnp.sum(jnp.where(m, x, 0.0)) / jnp.maximum(jnp.sum(m), 1)
    return out


def memory_probe(bundle, data: FrameData, task_names, *, tempofit: TempoFitConfig | None = None,
                 stride: int = 5, windows: int = 8, params=None) -> dict:
    """{task: {"windows": n, "layers": {layer: {metric: value}}}} (see the module docstring).

    ``stride``: control steps between two policy calls (the rollout's ``replan_every``; with
    ``tempofit.write_every = k`` the history frames are ``k·stride`` steps apart, and
    ``dk_frame`` / ``dv_frame`` compare the current frame with the newest stored one);
    ``windows``: probed current frames per task; ``tempofit``: the retrieval / injection
    settings (default: the paper's, ``TempoFitConfig()``; its ``layers`` are ignored: every
    layer is probed)."""
    tf = TempoFitConfig() if tempofit is None else tempofit
    if tf.retrieval != "kk" or tf.injection == "concat":
        raise ValueError(f"memory_probe: probes key-to-key retrieval with a residual injection, got "
                         f"retrieval={tf.retrieval!r}, injection={tf.injection!r}")
    params = bundle.params if params is None else params
    capture = _capture_fn(bundle)
    stats = jax.jit(_window_stats, static_argnums=(3,))
    dev = jax.tree.map(jnp.asarray, data)
    out = {}
    for ti, name in enumerate(task_names):
        win = probe_windows(data, ti, tf.capacity, stride * tf.write_every, windows)
        if win.shape[0] == 0:
            continue
        fr = gather_frames(dev, jnp.asarray(win.reshape(-1)), bundle.model.action_horizon)
        obs = bundle.adapter.train_batch(fr)["obs"]
        k, v, mask = capture(params, obs)
        n_w, c1 = win.shape
        k = k.reshape(k.shape[0], n_w, c1, *k.shape[2:])
        v = v.reshape(v.shape[0], n_w, c1, *v.shape[2:])
        mask = mask.reshape(n_w, c1, -1)
        layers = {}
        for l in range(k.shape[0]):
            layers[l] = {m: float(x) for m, x in stats(k[l], v[l], mask, tf).items()}
        out[name] = {"windows": int(n_w), "layers": layers}
    return out


def markdown(report: dict, tempofit: TempoFitConfig | None = None) -> str:
    """One table per task: a row per layer, a column per metric (memory layers marked *)."""
    tf = TempoFitConfig() if tempofit is None else tempofit
    lines = []
    for task, r in report.items():
        depth = len(r["layers"])
        mem_layers = set(tf.resolved_layers(depth))
        lines += [f"**{task}** ({r['windows']} frames, C = {tf.capacity}, β = {tf.beta}; * = TempoFit's layers)", "",
                  "| layer | " + " | ".join(METRICS) + " |", "|---|" + "---|" * len(METRICS)]
        for l, m in r["layers"].items():
            mark = "*" if int(l) in mem_layers else ""
            lines.append(f"| {l}{mark} | " + " | ".join(f"{m[k]:.3f}" for k in METRICS) + " |")
        lines.append("")
    return "\n".join(lines)
