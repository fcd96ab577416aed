"""``policy_step(params, state, obs) -> (actions, state')``: the one jitted function everything calls.

A step is: split the state's RNG key; run the prefix pass of the (frozen) π0 / π0.5 model with the
TempoFit hook at the memory layers (retrieve + inject before RoPE); sample the action chunk with
the flow sampler from the resulting prefix cache; write this frame's K/V into the memory. Shapes:
B episodes, AH action horizon, AD action dim, P prefix length of the model config.

Variants (all data, chosen in :func:`make_policy`):
  * ``TempoFitConfig(enabled=False)``: the memoryless policy (``PolicyState.memory`` is None).
  * TempoFit: ``PolicyState.memory`` is a :class:`~tempofit_jax.memory.state.KVMemory`.
  * frame stacking (the paper's "multi-frames" baseline), ``frame_stack=k > 1``: the model sees
    the last k frames' images as extra cameras ``"<cam>@t-1" … "<cam>@t-(k-1)"`` (placed after the
    current cameras, before the prompt); ``PolicyState.frames`` holds the k-1 past frames and
    their masks; frames not seen yet (episode start, after ``reset``) are masked out.

The state is donated to ``step``: the memory ring is updated in place, not copied. A state passed
to ``step`` must not be used again (use the returned one).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from tempofit_jax.config import Pi0Config, TempoFitConfig
from tempofit_jax.memory import state as mstate
from tempofit_jax.memory.checks import check_array, check_float_in, check_positive_int
from tempofit_jax.memory.hook import TempoFitHook
from tempofit_jax.memory.knobs import MemoryKnobs
from tempofit_jax.models import pi0

Array = jax.Array
Observation = pi0.Observation


def check_noise_scale(field: str, value) -> float:
    """``value`` as a float in [0, 1000] (the flow sampler's noise scale), or a ValueError naming ``field``."""
    return check_float_in(field, value, 0.0, 1e3)


@flax.struct.dataclass
class FrameStack:
    """Past frames of the frame-stacking baseline; index j along axis 1 is frame t-1-j.

    images: camera -> [B, k-1, H, W, 3] (observation image dtype).
    masks:  camera -> [B, k-1] bool, False for frames not seen yet or masked when seen.
    """

    images: dict[str, Array]
    masks: dict[str, Array]


@flax.struct.dataclass
class PolicyState:
    """memory: KVMemory or None (TempoFit off); frames: FrameStack or None; rng: typed PRNG key;
    knobs: None, or per-episode TempoFit settings (:class:`~tempofit_jax.memory.knobs.MemoryKnobs`:
    the policy's config is then a superset and each row acts as its own variant);
    episode_id: None (the flow noise of the batch is one draw from ``rng``), or int32 [B]: row
    ``b`` draws its noise from ``fold_in(step key, episode_id[b])``, so a row's actions do not
    depend on which rows share its batch (packed sweeps give every variant the same noise)."""

    memory: mstate.KVMemory | None
    frames: FrameStack | None
    rng: Array
    knobs: MemoryKnobs | None = None
    episode_id: Array | None = None


def stacked_camera_name(camera: str, lag: int) -> str:
    """The camera name of ``camera`` ``lag`` frames back in a frame-stacking config."""
    return f"{camera}@t-{lag}"


def frame_stack_config(model_config: Pi0Config, k: int) -> Pi0Config:
    """The model config whose camera list holds each camera k times (current, then t-1 … t-(k-1))."""
    k = check_positive_int("frame_stack_config: k", k)
    cams = model_config.camera_names
    past = tuple(stacked_camera_name(c, lag) for lag in range(1, k) for c in cams)
    return model_config.replace(camera_names=cams + past)


def _as_key(rng) -> Array:
    """A typed key in a fresh buffer (the state is donated: the caller's key must survive)."""
    if hasattr(rng, "dtype") and jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key):
        return jax.random.wrap_key_data(jnp.array(jax.random.key_data(rng), copy=True),
                                        impl=jax.random.key_impl(rng))
    if hasattr(rng, "dtype") and rng.dtype == jnp.uint32 and rng.shape == (2,):
        return jax.random.wrap_key_data(jnp.array(rng, copy=True))
    raise ValueError(
        "init_state: rng must be a typed PRNG key (jax.random.key(seed)) or uint32[2] key data, "
        f"got {getattr(rng, 'dtype', type(rng).__name__)} {getattr(rng, 'shape', '')}"
    )


@dataclasses.dataclass(eq=False)
class Policy:
    """A π0 / π0.5 policy with optional TempoFit memory or frame stacking; see module docstring.

    Attributes:
      model_config: the config of the observations (the un-stacked cameras).
      tempofit: the TempoFit switches.
      num_steps: Euler steps of the flow sampler.
      noise_scale: the sampler starts from ``noise_scale · N(0, I)`` (1 = openpi's sampler; 0 = a
        deterministic policy, the flow integrated from the origin; values in between are the
        "temperature" of the sampled chunk).
      frame_stack: k (1 = no frame stacking).
      sampler_unroll: unroll factor of the flow sampler's scan (``True``: all steps inlined).
      prefix_config: the config the model runs with (``frame_stack_config`` when k > 1).
      layers: the resolved memory layers (empty when TempoFit is off).
      trace_count: how many times ``step`` has been traced (a retrace counter for tests).
    """

    model_config: Pi0Config
    tempofit: TempoFitConfig
    num_steps: int
    frame_stack: int
    memory_dtype: Any
    sampler_unroll: int | bool = 1
    noise_scale: float = 1.0
    prefix_config: Pi0Config = dataclasses.field(init=False)
    layers: tuple[int, ...] = dataclasses.field(init=False)
    trace_count: int = dataclasses.field(init=False, default=0)

    def __post_init__(self):
        self.num_steps = check_positive_int("make_policy: num_steps", self.num_steps)
        self.frame_stack = check_positive_int("make_policy: frame_stack", self.frame_stack)
        self.noise_scale = check_noise_scale("make_policy: noise_scale", self.noise_scale)
        self.prefix_config = (
            frame_stack_config(self.model_config, self.frame_stack) if self.frame_stack > 1 else self.model_config
        )
        self.layers = self.tempofit.resolved_layers(self.model_config.depth) if self.tempofit.enabled else ()
        self.step = jax.jit(self._traced_step, donate_argnums=(1,))
        self.reset = jax.jit(self.reset_fn)

    # ------------------------------------------------------------------ state
    def init_state(self, batch_size: int, rng, *, knobs: MemoryKnobs | None = None,
                   episode_id=None) -> PolicyState:
        """A fresh state for ``batch_size`` episodes: empty memory / no past frames.

        ``knobs``: per-episode TempoFit settings (needs TempoFit on; ``memory.knobs.knobs_for``
        makes them); ``episode_id`` int [B]: per-row flow noise (see :class:`PolicyState`)."""
        b = check_positive_int("init_state: batch_size", batch_size)
        if knobs is not None:
            if not self.tempofit.enabled:
                raise ValueError("init_state: knobs need an enabled TempoFitConfig (the compiled superset)")
            knobs.check(b, len(self.layers))
        if episode_id is not None:
            episode_id = jnp.asarray(episode_id)
            check_array("init_state: episode_id", episode_id, (b,), kind="int")
            episode_id = episode_id.astype(jnp.int32)
        memory = None
        if self.tempofit.enabled:
            g = self.model_config.paligemma
            memory = mstate.init(len(self.layers), b, self.tempofit.capacity, self.prefix_config.prefix_len,
                                 g.num_kv_heads, g.head_dim, self.memory_dtype)
        frames = None
        if self.frame_stack > 1:
            n, size = self.frame_stack - 1, self.model_config.siglip.image_size
            cams = self.model_config.camera_names
            frames = FrameStack(
                images={c: jnp.zeros((b, n, size, size, 3), jnp.float32) for c in cams},
                masks={c: jnp.zeros((b, n), jnp.bool_) for c in cams},
            )
        return PolicyState(memory=memory, frames=frames, rng=_as_key(rng), knobs=knobs, episode_id=episode_id)

    def reset_fn(self, state: PolicyState, done_mask: Array) -> PolicyState:
        """Clears the episodes in ``done_mask`` [B] bool (memory and past frames); others untouched."""
        b = self._batch_size(state)
        check_array("Policy.reset: done_mask", done_mask, (b,), jnp.bool_)
        memory = None if state.memory is None else mstate.reset(state.memory, done_mask)
        frames = state.frames
        if frames is not None:
            frames = frames.replace(masks={c: m & ~done_mask[:, None] for c, m in frames.masks.items()})
        return state.replace(memory=memory, frames=frames)

    @staticmethod
    def _batch_size(state: PolicyState) -> int | None:
        if state.memory is not None:
            return state.memory.batch_size
        if state.frames is not None:
            return next(iter(state.frames.masks.values())).shape[0]
        return None

    # ------------------------------------------------------------------ step
    def prefix_fn(self, params, state: PolicyState, obs: Observation, acting: Array | None = None):
        """The prefix half of :meth:`step_fn`: the prefix pass (with the TempoFit hook when the
        state keeps a memory) and the memory write; returns ``(PrefixCache, state')`` with the
        state's rng untouched. The cache is what the action expert reads; diagnostics that ask
        what memory changes there (``eval.alias_probe``) call this instead of the whole step."""
        b = obs.tokenized_prompt.shape[0]
        want = self._batch_size(state)
        if want is not None and want != b:
            raise ValueError(
                f"policy_step: obs.tokenized_prompt has batch {b} but the PolicyState was made for "
                f"batch_size {want}"
            )
        frames = state.frames
        if frames is not None:
            obs, frames = self._stack_frames(obs, frames)
        hook = None
        if state.memory is not None:
            hook = TempoFitHook.create(self.tempofit, state.memory, self.model_config.depth, knobs=state.knobs)
        elif state.knobs is not None:
            raise ValueError("policy_step: PolicyState.knobs is set but the policy keeps no TempoFit memory")
        cache, _, hook_aux = pi0.prefix_pass(params, self.prefix_config, obs, kv_hook=hook)
        memory = state.memory
        if hook is not None:
            k_new, v_new = hook.collect_writes(hook_aux)
            every = self.tempofit.write_every if state.knobs is None else state.knobs.write_every
            keep = None
            if acting is not None:
                check_array("policy_step: acting", acting, (b,), jnp.bool_)
                if state.knobs is not None:
                    keep = acting | ~state.knobs.write_act
                elif self.tempofit.write_on == "act":
                    keep = acting
            if self.tempofit.write_novelty > 0:  # store only frames unlike the newest stored one
                kn = state.knobs
                thr = self.tempofit.write_novelty if kn is None else kn.write_novelty
                # at the lowest memory layer the row injects at: keys no injection has touched
                low = None if kn is None else jnp.argmax(kn.layer_on, axis=1).astype(jnp.int32)
                nov = mstate.novelty(memory, k_new, cache.mask, low)
                fresh = (jnp.asarray(thr, jnp.float32) <= 0) | (nov >= thr)
                keep = fresh if keep is None else keep & fresh
            memory = mstate.write(memory, k_new, v_new, cache.mask, every=every, keep=keep)
        return cache, state.replace(memory=memory, frames=frames)

    def step_fn(self, params, state: PolicyState, obs: Observation, acting: Array | None = None
                ) -> tuple[Array, PolicyState]:
        """The pure (un-jitted) step; ``step`` is its jitted, state-donating form.

        ``acting``: None (every episode executes this call's chunk), or bool [B] from a rollout
        that drops some chunks (``envs.rollout.HoldCommit``: False where an episode runs a
        committed chunk). With ``TempoFitConfig.write_on="act"`` (or a row's
        ``MemoryKnobs.write_act``) those episodes do not store this frame."""
        rng, noise_rng = jax.random.split(state.rng)
        cache, state = self.prefix_fn(params, state, obs, acting)
        b = obs.tokenized_prompt.shape[0]
        cfg = self.model_config
        shape = (cfg.action_horizon, cfg.action_dim)
        if state.episode_id is None:
            noise = jax.random.normal(noise_rng, (b,) + shape, jnp.float32)
        else:
            check_array("policy_step: PolicyState.episode_id", state.episode_id, (b,), jnp.int32)
            noise = jax.vmap(lambda e: jax.random.normal(jax.random.fold_in(noise_rng, e), shape, jnp.float32))(
                state.episode_id)
        if self.noise_scale != 1.0:
            noise = noise * jnp.float32(self.noise_scale)
        actions = pi0.sample_from_cache(params, self.prefix_config, cache, noise, num_steps=self.num_steps,
                                       unroll=self.sampler_unroll)
        return actions, state.replace(rng=rng)

    def _traced_step(self, params, state, obs, acting=None):
        self.trace_count += 1  # runs at trace time only
        return self.step_fn(params, state, obs, acting)

    def _stack_frames(self, obs: Observation, frames: FrameStack) -> tuple[Observation, FrameStack]:
        """The observation with the past frames as extra cameras, and the shifted frame stack."""
        images, masks = dict(obs.images), dict(obs.image_masks)
        new_images, new_masks = {}, {}
        for cam in self.model_config.camera_names:
            if cam not in obs.images or cam not in obs.image_masks:
                raise ValueError(
                    f"policy_step: obs.images / obs.image_masks need camera {cam!r} "
                    f"(cameras {self.model_config.camera_names}), got {sorted(obs.images)}"
                )
            past, past_mask = frames.images[cam], frames.masks[cam]  # [B,k-1,H,W,3], [B,k-1]
            check_array(f"policy_step: obs.images[{cam!r}]", obs.images[cam], (past.shape[0],) + past.shape[2:])
            check_array(f"policy_step: obs.image_masks[{cam!r}]", obs.image_masks[cam], past_mask.shape[:1], jnp.bool_)
            for j in range(past.shape[1]):
                images[stacked_camera_name(cam, j + 1)] = past[:, j].astype(obs.images[cam].dtype)
                masks[stacked_camera_name(cam, j + 1)] = past_mask[:, j]
            cur = obs.images[cam].astype(past.dtype)[:, None]
            new_images[cam] = jnp.concatenate([cur, past[:, :-1]], axis=1)
            new_masks[cam] = jnp.concatenate([obs.image_masks[cam][:, None], past_mask[:, :-1]], axis=1)
        return obs.replace(images=images, image_masks=masks), FrameStack(images=new_images, masks=new_masks)


def make_policy(
    model_config: Pi0Config,
    tempofit_config: TempoFitConfig,
    *,
    num_steps: int = 10,
    frame_stack: int = 1,
    memory_dtype=None,
    sampler_unroll: int | bool = 1,
    noise_scale: float = 1.0,
) -> Policy:
    """A :class:`Policy`. ``memory_dtype`` defaults to the model's compute dtype."""
    if memory_dtype is None:
        memory_dtype = jnp.bfloat16 if model_config.dtype == "bfloat16" else jnp.float32
    return Policy(model_config=model_config, tempofit=tempofit_config, num_steps=num_steps,
                  frame_stack=frame_stack, memory_dtype=memory_dtype, sampler_unroll=sampler_unroll,
                  noise_scale=noise_scale)


def make_policy_step(model_config: Pi0Config, tempofit_config: TempoFitConfig, **kwargs):
    """The jitted ``policy_step(params, state, obs) -> (actions, state')`` of :func:`make_policy`."""
    return make_policy(model_config, tempofit_config, **kwargs).step
