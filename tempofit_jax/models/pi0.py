"""π0 / π0.5 policies (openpi-compatible) as pure functions over openpi's param dict.

API (B batch, P prefix tokens, S suffix tokens, L depth, K kv heads, H head dim,
AH action horizon, AD action dim, D LM width, E action-expert width)::

    init_params(config, rng) -> params                 # openpi's tree, layers stacked on axis 0
    cast_params(params, dtype) -> params               # e.g. bfloat16 inference weights
    validate_observation(config, obs)                  # eager checks (shapes, dtypes, [-1,1] range)
    embed_prefix(params, config, obs) -> tokens [B,P,D], mask [B,P], ar_mask [P]
    prefix_pass(params, config, obs, *, kv_hook=None) -> (PrefixCache, prefix_out [B,P,D], hook_aux)
    prefix_forward(params, config, obs, *, kv_hook=None) -> PrefixOutputs (all intermediates)
    embed_suffix(params, config, state, x_t, time) -> tokens [B,S,E], mask [B,S], ar_mask [S], adarms_cond
    suffix_forward(params, config, cache, x_t, time) -> SuffixOutputs (all intermediates, v_t)
    velocity(params, config, cache, x_t [B,AH,AD], time [B]) -> v_t [B,AH,AD]
    sample_from_cache(params, config, cache, noise, *, num_steps=None, return_trajectory=False)
        -> actions [B,AH,AD]  (or (actions, Trajectory) with return_trajectory)
    sample_actions(params, config, obs, noise, *, num_steps=None, kv_hook=None) -> [B,AH,AD]
    forward_uncached(params, config, obs, x_t, time) -> dict (one prefix+suffix pass, as in training)
    draw_loss_noise_time(rng, actions_shape) -> (noise, time)   # openpi's split/normal/beta draws
    loss_terms_from_draws(params, config, obs, actions, noise, time) -> dict
    loss_terms(params, config, rng, obs, actions) -> dict;  compute_loss(...) -> loss [B,AH]

Conventions (shared/fixtures/openpi/README.md): cameras embedded in ``config.camera_names``
order, 256 (=(image/patch)²) SigLIP tokens each, then the prompt (embedding × sqrt(D));
positions ``cumsum(mask) - 1``; flow time t=1 is noise, t=0 the action; Euler with
``dt = -1/num_steps`` and the time accumulated in float32; π0's suffix is the state token plus
AH action/time tokens, π0.5's the AH action tokens with the time MLP as adaRMS condition.

``PrefixCache`` carries the observation's ``state`` (``[B,AD]``) besides the keys and values, so
``velocity`` / ``sample_from_cache`` can build π0's state token (π0.5 ignores it).

The memory hook (``kv_hook``, see :mod:`tempofit_jax.models.gemma`) is called only inside
``prefix_pass`` at the hook's layers; the cache then holds the hook's (RoPE'd) keys/values.
This module never imports ``tempofit_jax.memory``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from tempofit_jax.config import Pi0Config
from tempofit_jax.models import gemma, siglip
from tempofit_jax.models.gemma import KVHook

Array = jax.Array
F32 = jnp.float32
TIME_MIN_PERIOD = 4e-3
TIME_MAX_PERIOD = 4.0


@flax.struct.dataclass
class Observation:
    """Batch-first model input."""

    images: dict[str, Array]        # camera -> [B,H,W,3] float32 (or bfloat16) in [-1,1]
    image_masks: dict[str, Array]   # camera -> [B] bool
    state: Array                    # [B,AD] float32 (π0 state token; π0.5 ignores it)
    tokenized_prompt: Array         # [B,T] int32
    tokenized_prompt_mask: Array    # [B,T] bool


@flax.struct.dataclass
class PrefixCache:
    """Prefix KV cache, as openpi's gemma module returns it, plus the prefix validity."""

    k: Array                  # [L,B,P,K,H] keys WITH RoPE applied
    v: Array                  # [L,B,P,K,H]
    mask: Array               # [B,P] bool prefix validity
    state: Array | None = None  # [B,AD] observation state (needed by π0's state token)


class SuffixOutputs(NamedTuple):
    """Everything one cached denoising step computes (shapes for S suffix tokens)."""

    tokens: Array          # [B,S,E] suffix embedding
    mask: Array            # [B,S] bool
    ar_mask: Array         # [S] bool
    adarms_cond: Array | None  # [B,E] (π0.5) or None
    attn_mask: Array       # [B,S,S] suffix-to-suffix
    full_attn_mask: Array  # [B,S,P+S]
    positions: Array       # [B,S] int32
    out: Array             # [B,S,E] final-normed action-expert output
    v_t: Array             # [B,AH,AD] float32


class Trajectory(NamedTuple):
    x: Array      # [num_steps+1,B,AH,AD] iterates at t = 1, 1+dt, ..., 0 (x[0] is the noise)
    v: Array      # [num_steps,B,AH,AD] velocity at each step
    times: Array  # [num_steps] float32 t at each step


def compute_dtype(config: Pi0Config):
    return jnp.bfloat16 if config.dtype == "bfloat16" else F32


def _configs(config: Pi0Config):
    return (config.paligemma, config.action_expert)


# ------------------------------------------------------------------------------------------
# Small pieces
# ------------------------------------------------------------------------------------------

def make_attn_mask(input_mask: Array, ar_mask: Array) -> Array:
    """big_vision prefix-LM mask. input_mask [B,N] bool, ar_mask [N] or [B,N] -> [B,N,N] bool.

    Token i attends to valid token j iff cumsum(ar)[j] <= cumsum(ar)[i] (and i is valid).
    """
    ar_mask = jnp.broadcast_to(ar_mask, input_mask.shape)
    cs = jnp.cumsum(ar_mask, axis=1)
    attn = cs[:, None, :] <= cs[:, :, None]
    valid = input_mask[:, None, :] & input_mask[:, :, None]
    return attn & valid


def posemb_sincos(pos: Array, dim: int, min_period: float, max_period: float) -> Array:
    """Sine-cosine embedding of scalar positions. pos [B] -> [B,dim] float32 (sin half, cos half)."""
    if dim % 2:
        raise ValueError(f"posemb_sincos: dim must be even, got {dim}")
    fraction = jnp.linspace(0.0, 1.0, dim // 2)
    period = min_period * (max_period / min_period) ** fraction
    x = jnp.einsum("i,j->ij", pos, 1.0 / period * 2 * jnp.pi, precision=jax.lax.Precision.HIGHEST)
    return jnp.concatenate([jnp.sin(x), jnp.cos(x)], axis=-1)


def _linear(p: dict, x: Array) -> Array:
    """nnx.Linear with float32 promotion (openpi's projections run in float32). x [...,I] -> [...,O]."""
    return jnp.dot(x.astype(F32), p["kernel"].astype(F32)) + p["bias"].astype(F32)


# ------------------------------------------------------------------------------------------
# Input checks
# ------------------------------------------------------------------------------------------

def _fail(field: str, expected: str, got) -> None:
    raise ValueError(f"Observation.{field}: expected {expected}, got {got}")


def _desc(x) -> str:
    return f"shape {tuple(np.shape(x))} dtype {getattr(x, 'dtype', type(x).__name__)}"


def check_observation_shapes(config: Pi0Config, obs: Observation) -> int:
    """Static (trace-time) checks of shapes and dtypes; returns the batch size B."""
    if not isinstance(obs, Observation):
        raise TypeError(f"expected an Observation, got {type(obs).__name__}")
    want, got = set(config.camera_names), set(obs.images)
    if got != want:
        raise ValueError(f"Observation.images: expected cameras {list(config.camera_names)}, got "
                         f"{sorted(got)} (missing {sorted(want - got)}, unexpected {sorted(got - want)})")
    if set(obs.image_masks) != want:
        raise ValueError(f"Observation.image_masks: expected cameras {list(config.camera_names)}, "
                         f"got {sorted(obs.image_masks)}")
    b = np.shape(obs.state)[0] if np.ndim(obs.state) >= 1 else None
    size = config.siglip.image_size
    for cam in config.camera_names:
        img = obs.images[cam]
        if np.shape(img) != (b, size, size, 3):
            _fail(f"images[{cam!r}]", f"shape [B={b},{size},{size},3] (image size {size}x{size})", _desc(img))
        if jnp.dtype(img.dtype) not in (jnp.dtype(F32), jnp.dtype(jnp.bfloat16)):
            _fail(f"images[{cam!r}]", "dtype float32 or bfloat16 (values in [-1,1])", _desc(img))
        m = obs.image_masks[cam]
        if np.shape(m) != (b,) or jnp.dtype(m.dtype) != jnp.bool_:
            _fail(f"image_masks[{cam!r}]", f"[B={b}] bool", _desc(m))
    if np.shape(obs.state) != (b, config.action_dim) or not jnp.issubdtype(obs.state.dtype, jnp.floating):
        _fail("state", f"[B,{config.action_dim}] float32", _desc(obs.state))
    tp, tm = obs.tokenized_prompt, obs.tokenized_prompt_mask
    if np.ndim(tp) != 2 or np.shape(tp)[0] != b:
        _fail("tokenized_prompt", f"[B={b},{config.max_token_len}] int32", _desc(tp))
    if np.shape(tp)[1] > config.max_token_len:
        _fail("tokenized_prompt", f"at most max_token_len={config.max_token_len} tokens "
              f"(prompt longer than max_token_len)", _desc(tp))
    if np.shape(tp)[1] != config.max_token_len:
        _fail("tokenized_prompt", f"[B,{config.max_token_len}] (pad to max_token_len)", _desc(tp))
    if jnp.dtype(tp.dtype) != jnp.int32:
        _fail("tokenized_prompt", "dtype int32", _desc(tp))
    if np.shape(tm) != np.shape(tp) or jnp.dtype(tm.dtype) != jnp.bool_:
        _fail("tokenized_prompt_mask", f"[B={b},{config.max_token_len}] bool", _desc(tm))
    return b


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def validate_observation(config: Pi0Config, obs: Observation) -> None:
    """Eager input checks (call outside jit): shapes and dtypes, images in [-1,1] and finite,
    token ids in [0, vocab_size). Raises ValueError naming the field, what was expected and got."""
    check_observation_shapes(config, obs)
    for cam in config.camera_names:
        img = obs.images[cam]
        if not _is_concrete(img):
            continue
        a = np.asarray(img, dtype=np.float32)
        if not np.all(np.isfinite(a)) or (a.size and (a.min() < -1.0 or a.max() > 1.0)):
            _fail(f"images[{cam!r}]", "finite values in [-1,1] (convert uint8 with x/255*2-1)",
                  f"range [{np.nanmin(a):.4g}, {np.nanmax(a):.4g}]" + ("" if np.all(np.isfinite(a)) else " with NaN/inf"))
    if _is_concrete(obs.tokenized_prompt):
        ids = np.asarray(obs.tokenized_prompt)
        if ids.size and (ids.min() < 0 or ids.max() >= config.vocab_size):
            _fail("tokenized_prompt", f"ids in [0, vocab_size={config.vocab_size})",
                  f"ids in [{ids.min()}, {ids.max()}]")
    if _is_concrete(obs.state) and not np.all(np.isfinite(np.asarray(obs.state, np.float32))):
        _fail("state", "finite values", "NaN/inf")


# ------------------------------------------------------------------------------------------
# Embeddings
# ------------------------------------------------------------------------------------------

def embed_prefix(params: dict, config: Pi0Config, obs: Observation) -> tuple[Array, Array, Array]:
    """Prefix tokens [B,P,D] (compute dtype), mask [B,P] bool, ar_mask [P] bool (all False).

    P = n_cameras × tokens_per_camera + max_token_len. All cameras go through SigLIP in one batch.
    """
    b = check_observation_shapes(config, obs)
    dtype = compute_dtype(config)
    pg = params["PaliGemma"]
    cams = config.camera_names
    n = config.tokens_per_camera
    stacked = jnp.concatenate([obs.images[c].astype(F32) for c in cams], axis=0)
    img_tokens = siglip.encode(pg["img"], config.siglip, stacked, dtype=dtype)   # [C*B,N,D]
    img_tokens = img_tokens.reshape(len(cams), b, n, -1).transpose(1, 0, 2, 3).reshape(b, len(cams) * n, -1)
    img_mask = jnp.stack([obs.image_masks[c] for c in cams], axis=1)            # [B,C]
    img_mask = jnp.repeat(img_mask, n, axis=1)                                  # [B,C*N]
    txt = gemma.embed_tokens(pg["llm"], obs.tokenized_prompt, dtype)
    tokens = jnp.concatenate([img_tokens.astype(dtype), txt], axis=1)
    mask = jnp.concatenate([img_mask, obs.tokenized_prompt_mask], axis=1)
    ar_mask = jnp.zeros((tokens.shape[1],), jnp.bool_)
    return tokens, mask, ar_mask


def embed_suffix(params: dict, config: Pi0Config, state: Array | None, x_t: Array, time: Array):
    """Suffix tokens [B,S,E] float32, mask [B,S], ar_mask [S], adarms_cond [B,E] | None.

    π0: [state token, AH action+time tokens], ar [1,1,0,...]; π0.5: AH action tokens, ar [1,0,...],
    time MLP output as the adaRMS condition.
    """
    b, ah, ad = x_t.shape
    if (ah, ad) != (config.action_horizon, config.action_dim):
        raise ValueError(f"x_t: expected [B,{config.action_horizon},{config.action_dim}], got {tuple(x_t.shape)}")
    if time.shape != (b,):
        raise ValueError(f"time: expected [B={b}], got {tuple(time.shape)}")
    width = config.action_expert.width
    action_tokens = _linear(params["action_in_proj"], x_t)
    time_emb = posemb_sincos(time, width, TIME_MIN_PERIOD, TIME_MAX_PERIOD)
    if config.pi05:
        cond = jax.nn.swish(_linear(params["time_mlp_in"], time_emb))
        cond = jax.nn.swish(_linear(params["time_mlp_out"], cond))
        tokens = action_tokens
        ar = [True] + [False] * (ah - 1)
    else:
        if state is None or state.shape != (b, config.action_dim):
            got = None if state is None else tuple(state.shape)
            raise ValueError(f"state: π0 needs [B={b},{config.action_dim}] (PrefixCache.state), got {got}")
        state_token = _linear(params["state_proj"], state)[:, None, :]
        time_tokens = jnp.broadcast_to(time_emb[:, None, :], (b, ah, width))
        at = jnp.concatenate([action_tokens, time_tokens], axis=-1)
        at = _linear(params["action_time_mlp_out"], jax.nn.swish(_linear(params["action_time_mlp_in"], at)))
        tokens = jnp.concatenate([state_token, at], axis=1)
        cond = None
        ar = [True, True] + [False] * (ah - 1)
    mask = jnp.ones(tokens.shape[:2], jnp.bool_)
    return tokens, mask, jnp.array(ar, jnp.bool_), cond


# ------------------------------------------------------------------------------------------
# Passes
# ------------------------------------------------------------------------------------------

class PrefixOutputs(NamedTuple):
    """Everything the prefix pass computes."""

    tokens: Array         # [B,P,D] prefix embedding (compute dtype)
    mask: Array           # [B,P] bool
    ar_mask: Array        # [P] bool
    attn_mask: Array      # [B,P,P] bool
    positions: Array      # [B,P] int32
    cache: "PrefixCache"
    out: Array            # [B,P,D] final-normed LM output
    hook_aux: dict        # {layer: aux}


def prefix_forward(params: dict, config: Pi0Config, obs: Observation, *,
                   kv_hook: KVHook | None = None) -> PrefixOutputs:
    """The prefix-only pass with all its intermediates (see :func:`prefix_pass`)."""
    tokens, mask, ar = embed_prefix(params, config, obs)
    attn = make_attn_mask(mask, ar)
    positions = (jnp.cumsum(mask, axis=1) - 1).astype(jnp.int32)
    (out, _), (k, v), aux = gemma.decoder(
        params["PaliGemma"]["llm"], _configs(config), [tokens, None], positions, attn,
        dtype=compute_dtype(config), kv_hook=kv_hook, token_mask=mask)
    cache = PrefixCache(k=k, v=v, mask=mask, state=obs.state)
    return PrefixOutputs(tokens, mask, ar, attn, positions, cache, out, aux)


def prefix_pass(params: dict, config: Pi0Config, obs: Observation, *, kv_hook: KVHook | None = None):
    """Prefix-only decoder pass (the memory hook, if any, is called here).

    Returns:
      (PrefixCache(k [L,B,P,K,H] RoPE'd, v, mask [B,P], state [B,AD]), prefix_out [B,P,D] (final-normed,
      compute dtype), hook_aux ``{layer: aux}`` (empty without a hook)).
    """
    po = prefix_forward(params, config, obs, kv_hook=kv_hook)
    return po.cache, po.out, po.hook_aux


def _check_cache(config: Pi0Config, cache: PrefixCache) -> None:
    if not isinstance(cache, PrefixCache):
        raise TypeError(f"expected a PrefixCache, got {type(cache).__name__}")
    c = config.paligemma
    l, b, p = cache.k.shape[:3]
    want = (c.depth, b, p, c.num_kv_heads, c.head_dim)
    if cache.k.shape != want or cache.v.shape != want:
        raise ValueError(f"PrefixCache.k/v: expected [L={c.depth},B,P,K={c.num_kv_heads},H={c.head_dim}], "
                         f"got {tuple(cache.k.shape)} / {tuple(cache.v.shape)}")
    if cache.mask.shape != (b, p) or cache.mask.dtype != jnp.bool_:
        raise ValueError(f"PrefixCache.mask: expected [B={b},P={p}] bool, got {tuple(cache.mask.shape)} {cache.mask.dtype}")


def suffix_forward(params: dict, config: Pi0Config, cache: PrefixCache, x_t: Array, time: Array) -> SuffixOutputs:
    """One cached action-expert pass at (x_t [B,AH,AD], time [B]); returns all intermediates."""
    _check_cache(config, cache)
    tokens, mask, ar, cond = embed_suffix(params, config, cache.state, x_t, time)
    s = tokens.shape[1]
    suffix_attn = make_attn_mask(mask, ar)
    prefix_attn = jnp.broadcast_to(cache.mask[:, None, :], (mask.shape[0], s, cache.mask.shape[1]))
    full = jnp.concatenate([prefix_attn, suffix_attn], axis=-1)
    positions = (jnp.sum(cache.mask, axis=-1)[:, None] + jnp.cumsum(mask, axis=-1) - 1).astype(jnp.int32)
    (_, out), _, _ = gemma.decoder(
        params["PaliGemma"]["llm"], _configs(config), [None, tokens], positions, full, [None, cond],
        dtype=compute_dtype(config), kv_cache=(cache.k, cache.v))
    v_t = _linear(params["action_out_proj"], out[:, -config.action_horizon:])
    return SuffixOutputs(tokens, mask, ar, cond, suffix_attn, full, positions, out, v_t)


def velocity(params: dict, config: Pi0Config, cache: PrefixCache, x_t: Array, time: Array) -> Array:
    """Flow velocity v_t [B,AH,AD] float32 at x_t [B,AH,AD], time [B], using the prefix cache."""
    return suffix_forward(params, config, cache, x_t, time).v_t


def sample_from_cache(params: dict, config: Pi0Config, cache: PrefixCache, noise: Array, *,
                      num_steps: int | None = None, return_trajectory: bool = False,
                      unroll: int | bool = 1):
    """Euler flow sampling from t=1 (noise [B,AH,AD]) to t=0 with dt = -1/num_steps (a lax.scan).

    ``unroll``: the scan's unroll factor (``True``: every step inlined, one straight-line
    program of ``num_steps`` action-expert passes; same arithmetic as the loop).
    Returns actions [B,AH,AD] float32, or (actions, Trajectory) with ``return_trajectory``.
    """
    steps = config.num_flow_steps if num_steps is None else int(num_steps)
    if steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {steps}")
    if not isinstance(unroll, (bool, int)) or (not isinstance(unroll, bool) and unroll < 1):
        raise ValueError(f"unroll must be True/False or an int >= 1, got {unroll!r}")
    want = (cache.mask.shape[0], config.action_horizon, config.action_dim)
    if tuple(noise.shape) != want:
        raise ValueError(f"noise: expected {list(want)} [B,AH,AD], got {tuple(noise.shape)}")
    dt = -1.0 / steps
    b = noise.shape[0]

    def step(carry, _):
        x, t = carry
        v = velocity(params, config, cache, x, jnp.broadcast_to(t, (b,)))
        return (x + dt * v, t + dt), (x, v, t)

    init = (noise.astype(F32), jnp.asarray(1.0, F32))
    (x0, _), (xs, vs, ts) = jax.lax.scan(step, init, None, length=steps, unroll=unroll)
    if not return_trajectory:
        return x0
    return x0, Trajectory(x=jnp.concatenate([xs, x0[None]], axis=0), v=vs, times=ts)


def sample_actions(params: dict, config: Pi0Config, obs: Observation, noise: Array, *,
                   num_steps: int | None = None, kv_hook: KVHook | None = None) -> Array:
    """prefix_pass + sample_from_cache: actions [B,AH,AD] float32 from noise [B,AH,AD]."""
    cache, _, _ = prefix_pass(params, config, obs, kv_hook=kv_hook)
    return sample_from_cache(params, config, cache, noise, num_steps=num_steps)


def forward_uncached(params: dict, config: Pi0Config, obs: Observation, x_t: Array, time: Array) -> dict:
    """One prefix+suffix pass without a cache (the training path; no hook).

    Returns dict: ``v_t`` [B,AH,AD], ``attn_mask`` [B,P+S,P+S], ``positions`` [B,P+S],
    ``prefix_out`` [B,P,D], ``suffix_out`` [B,S,E].
    """
    p_tok, p_mask, p_ar = embed_prefix(params, config, obs)
    s_tok, s_mask, s_ar, cond = embed_suffix(params, config, obs.state, x_t, time)
    mask = jnp.concatenate([p_mask, s_mask], axis=1)
    ar = jnp.concatenate([p_ar, s_ar], axis=0)
    attn = make_attn_mask(mask, ar)
    positions = (jnp.cumsum(mask, axis=1) - 1).astype(jnp.int32)
    (p_out, s_out), _, _ = gemma.decoder(
        params["PaliGemma"]["llm"], _configs(config), [p_tok, s_tok], positions, attn, [None, cond],
        dtype=compute_dtype(config))
    v_t = _linear(params["action_out_proj"], s_out[:, -config.action_horizon:])
    return {"v_t": v_t, "attn_mask": attn, "positions": positions, "prefix_out": p_out, "suffix_out": s_out}


def draw_loss_noise_time(rng, actions_shape: tuple[int, ...]) -> tuple[Array, Array]:
    """openpi's draws for the loss: ``split(rng, 3)`` -> (preprocess, noise, time) keys;
    noise ~ N(0,1) [*actions_shape] float32; time ~ Beta(1.5,1)·0.999 + 0.001 [B] float32."""
    _, noise_rng, time_rng = jax.random.split(rng, 3)
    noise = jax.random.normal(noise_rng, actions_shape)
    time = jax.random.beta(time_rng, 1.5, 1, actions_shape[:-2]) * 0.999 + 0.001
    return noise, time


def flow_matching_targets(actions: Array, noise: Array, time: Array) -> tuple[Array, Array]:
    """x_t = t·noise + (1-t)·actions and u_t = noise - actions. [B,AH,AD] x2, time [B]."""
    te = time[..., None, None]
    return te * noise + (1 - te) * actions, noise - actions


def loss_terms_from_draws(params: dict, config: Pi0Config, obs: Observation, actions: Array,
                          noise: Array, time: Array) -> dict:
    """Flow-matching loss at given noise [B,AH,AD] and time [B]: x_t = t·noise + (1-t)·actions,
    u_t = noise - actions, loss = mean over AD of (v_t - u_t)².

    Returns dict: ``loss`` [B,AH], ``noise``, ``x_t``, ``u_t``, ``v_t`` [B,AH,AD], ``time`` [B].
    """
    want = (np.shape(obs.state)[0], config.action_horizon, config.action_dim)
    for name, x, shape in (("actions", actions, want), ("noise", noise, want), ("time", time, want[:1])):
        if tuple(np.shape(x)) != shape:
            raise ValueError(f"{name}: expected {list(shape)}, got {tuple(np.shape(x))}")
    x_t, u_t = flow_matching_targets(actions.astype(F32), noise, time)
    v_t = forward_uncached(params, config, obs, x_t, time)["v_t"]
    loss = jnp.mean(jnp.square(v_t - u_t), axis=-1)
    return {"loss": loss, "noise": noise, "time": time, "x_t": x_t, "u_t": u_t, "v_t": v_t}


def loss_terms(params: dict, config: Pi0Config, rng, obs: Observation, actions: Array) -> dict:
    """:func:`loss_terms_from_draws` with noise and time drawn from ``rng`` as openpi draws them
    (:func:`draw_loss_noise_time`). ``rng``: a PRNG key (typed, or raw uint32 [2])."""
    noise, time = draw_loss_noise_time(rng, tuple(actions.shape))
    return loss_terms_from_draws(params, config, obs, actions, noise, time)


def compute_loss(params: dict, config: Pi0Config, rng, obs: Observation, actions: Array) -> Array:
    """Per-step flow-matching loss [B,AH] (mean over AD of (v_t - u_t)²)."""
    return loss_terms(params, config, rng, obs, actions)["loss"]


# ------------------------------------------------------------------------------------------
# Params
# ------------------------------------------------------------------------------------------

def _init_linear(rng, fan_in: int, fan_out: int) -> dict:
    k1, k2 = jax.random.split(rng)
    return {"kernel": jax.random.normal(k1, (fan_in, fan_out), F32) / np.sqrt(fan_in),
            "bias": 0.1 * jax.random.normal(k2, (fan_out,), F32)}


def init_params(config: Pi0Config, rng) -> dict:
    """Random params with exactly openpi's tree (names, shapes, float32) for ``config``.

    Values are non-degenerate (no zero-initialised head / adaRMS), so every input matters.
    Use ``jax.eval_shape(lambda: init_params(config, rng))`` for shapes only.
    """
    k_llm, k_img, *k = jax.random.split(rng, 8)
    e, d, ad = config.action_expert.width, config.paligemma.width, config.action_dim
    params: dict[str, Any] = {
        "PaliGemma": {
            "llm": gemma.init_decoder_params(k_llm, _configs(config), (False, config.pi05), config.vocab_size),
            "img": siglip.init_siglip_params(k_img, config.siglip, d),
        },
        "action_in_proj": _init_linear(k[0], ad, e),
        "action_out_proj": _init_linear(k[1], e, ad),
    }
    if config.pi05:
        params["time_mlp_in"] = _init_linear(k[2], e, e)
        params["time_mlp_out"] = _init_linear(k[3], e, e)
    else:
        params["state_proj"] = _init_linear(k[2], ad, e)
        params["action_time_mlp_in"] = _init_linear(k[3], 2 * e, e)
        params["action_time_mlp_out"] = _init_linear(k[4], e, e)
    return params


def init_params_numpy(config: Pi0Config, seed: int = 0) -> dict:
    """Random params in openpi's tree drawn with NumPy: no XLA compile of an init (the threefry
    init of ``init_params`` compiles for about a minute on a small CPU). Weights are
    N(0, 1/fan_in) with fan_in the second-to-last axis, biases 0.1·N(0,1), norm scales
    1 + 0.1·N(0,1), the token embedding N(0,1). For tests, benchmarks and smoke runs."""
    rng = np.random.default_rng(seed)

    def leaf(path, sds):
        last = str(getattr(path[-1], "key", path[-1]))
        x = rng.normal(size=sds.shape)
        if last == "scale":
            x = 1.0 + 0.1 * x
        elif last == "bias":
            x = 0.1 * x
        elif len(sds.shape) >= 2 and last != "input_embedding":
            x = x / np.sqrt(sds.shape[-2])
        return jnp.asarray(x, sds.dtype)

    return jax.tree_util.tree_map_with_path(leaf, param_shapes(config))


def param_shapes(config: Pi0Config) -> dict:
    """The param tree of ``config`` as ``jax.ShapeDtypeStruct`` leaves (no memory allocated)."""
    return jax.eval_shape(lambda: init_params(config, jax.random.key(0)))


def cast_params(params: dict, dtype) -> dict:
    """A copy of ``params`` with every floating leaf cast to ``dtype`` ("float32" / "bfloat16").

    bfloat16 weights halve weight reads; compute still runs in ``config.dtype`` (weights are cast
    to the activation dtype at use, norms/RoPE/softmax stay float32).
    """
    dt = jnp.dtype(dtype)
    if dt not in (jnp.dtype(F32), jnp.dtype(jnp.bfloat16)):
        raise ValueError(f"cast_params: dtype must be float32 or bfloat16, got {dt.name}")

    def cast(path, x):
        if not hasattr(x, "dtype"):
            raise TypeError(f"cast_params: leaf {jax.tree_util.keystr(path)} is not an array "
                            f"({type(x).__name__})")
        return x.astype(dt) if jnp.issubdtype(x.dtype, jnp.floating) else x

    return jax.tree_util.tree_map_with_path(cast, params)
