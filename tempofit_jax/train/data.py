"""Demo frames held in (device) memory, and random single-frame batches with action chunks.

A ``FrameData`` is every control step of every demo episode, concatenated (N frames):

  ============  ======================  ====================================================
  field         shape                   meaning
  ============  ======================  ====================================================
  images        {cam: uint8[N,H,W,3]}   the env cameras, in env order
  state         float32 [N, Ds]         the env proprio at that frame (env units)
  actions       float32 [N, Da]         the expert's action at that frame (env units)
  tokens        int32 [N, T]            the episode's instruction tokens (env ``obs["tokens"]``)
  token_mask    bool [N, T]
  episode_end   int32 [N]               index one past the last frame of the frame's episode
  task          int32 [N]               task index (into the suite's task list)
  ============  ======================  ====================================================

A sample is *one* frame (the policy is memoryless by construction) and the expert's action
chunk from that frame: ``actions[i : i + AH]``, where steps past the episode's end repeat its
last action (the "hold" a finished expert would issue). Sampling is a pure jit-able gather, so
the dataset can live on the accelerator and the train step draws its own batch.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array


@flax.struct.dataclass
class FrameData:
    """All demo frames; see the module docstring for shapes."""

    images: dict
    state: Array
    actions: Array
    tokens: Array
    token_mask: Array
    episode_end: Array
    task: Array

    @property
    def n_frames(self) -> int:
        return int(self.state.shape[0])

    @property
    def n_episodes(self) -> int:
        """Distinct episodes (one per distinct ``episode_end``)."""
        return int(np.unique(np.asarray(self.episode_end)).size)


def _expect(name, x, ndim, dtype_kind, n=None):
    x = np.asarray(x)
    if x.ndim != ndim or (dtype_kind and x.dtype.kind not in dtype_kind) or (n is not None and x.shape[0] != n):
        raise ValueError(
            f"FrameData.{name}: expected {ndim}-D, dtype kind {dtype_kind!r}"
            + (f", {n} frames" if n is not None else "")
            + f"; got shape {x.shape}, dtype {x.dtype}"
        )
    return x


def make_frame_data(images: dict, state, actions, tokens, token_mask, episode_id, task) -> FrameData:
    """Validate and assemble numpy arrays into a ``FrameData``.

    ``episode_id`` [N] int: frames of one episode are contiguous and in time order; a new id
    starts a new episode. Returns numpy-backed data (``jax.device_put`` it to move it).
    """
    state = _expect("state", state, 2, "f")
    n = state.shape[0]
    if n < 1:
        raise ValueError("FrameData: no frames")
    actions = _expect("actions", actions, 2, "f", n)
    tokens = _expect("tokens", tokens, 2, "iu", n)
    token_mask = _expect("token_mask", token_mask, 2, "b", n)
    if token_mask.shape != tokens.shape:
        raise ValueError(f"FrameData.token_mask: shape {token_mask.shape} != tokens shape {tokens.shape}")
    episode_id = _expect("episode_id", episode_id, 1, "iu", n)
    task = _expect("task", task, 1, "iu", n)
    imgs = {}
    for cam, im in images.items():
        im = _expect(f"images[{cam!r}]", im, 4, "u", n)
        if im.dtype != np.uint8 or im.shape[-1] != 3:
            raise ValueError(f"FrameData.images[{cam!r}]: expected uint8 [N,H,W,3], got {im.dtype} {im.shape}")
        imgs[cam] = im
    if not imgs:
        raise ValueError("FrameData.images: no cameras")
    # episode boundaries: a frame's episode ends where the id next changes
    change = np.flatnonzero(np.diff(episode_id) != 0) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [n]])
    if len(np.unique(episode_id[starts])) != len(starts):
        raise ValueError("FrameData.episode_id: an episode's frames are not contiguous")
    episode_end = np.repeat(ends, ends - starts).astype(np.int32)
    return FrameData(
        images=imgs, state=state.astype(np.float32), actions=actions.astype(np.float32),
        tokens=tokens.astype(np.int32), token_mask=token_mask.astype(bool),
        episode_end=episode_end, task=task.astype(np.int32),
    )


def concat_frames(parts) -> FrameData:
    """Concatenate ``FrameData`` sets into one (numpy-backed), e.g. the demos of several DAgger
    rounds (dataset aggregation). Every part must hold the same cameras at the same image size,
    and the same state, action and token sizes; each part's ``episode_end`` is shifted by the
    frames before it, so episodes stay whole and never run into the next part."""
    parts = list(parts)
    if not parts:
        raise ValueError("concat_frames: no FrameData given")

    def sig(d):
        return (tuple((c, tuple(np.shape(im)[1:])) for c, im in d.images.items()), np.shape(d.state)[1:],
                np.shape(d.actions)[1:], np.shape(d.tokens)[1:])

    want = sig(parts[0])
    for i, d in enumerate(parts[1:], 1):
        if sig(d) != want:
            raise ValueError(f"concat_frames: part {i} holds (cameras+image shapes, state, actions, tokens) "
                             f"{sig(d)}; part 0 holds {want}")
    offsets = np.cumsum([0] + [d.n_frames for d in parts[:-1]])
    cat = lambda f: np.concatenate([np.asarray(getattr(d, f)) for d in parts])
    return FrameData(
        images={c: np.concatenate([np.asarray(d.images[c]) for d in parts]) for c in parts[0].images},
        state=cat("state"), actions=cat("actions"), tokens=cat("tokens"), token_mask=cat("token_mask"),
        episode_end=np.concatenate([np.asarray(d.episode_end, np.int64) + o for d, o in zip(parts, offsets)]
                                   ).astype(np.int32),
        task=cat("task"),
    )


def chunk_indices(idx: Array, episode_end: Array, horizon: int) -> Array:
    """idx [B] frame indices -> [B, horizon] indices of the chunk, clamped to the episode's last frame."""
    steps = idx[:, None] + jnp.arange(horizon)[None, :]
    return jnp.minimum(steps, episode_end[idx][:, None] - 1)


def gather_frames(data: FrameData, idx: Array, horizon: int) -> dict:
    """The frames ``idx`` [B] with their action chunks.

    Returns {"images": {cam: uint8 [B,H,W,3]}, "state": [B,Ds], "actions": [B,horizon,Da],
    "tokens": [B,T], "token_mask": [B,T], "task": [B]}.
    """
    ci = chunk_indices(idx, data.episode_end, horizon)
    return {
        "images": {c: im[idx] for c, im in data.images.items()},
        "state": data.state[idx],
        "actions": data.actions[ci],
        "tokens": data.tokens[idx],
        "token_mask": data.token_mask[idx],
        "task": data.task[idx],
    }


def sample_frames(data: FrameData, rng: Array, batch_size: int, horizon: int) -> dict:
    """``batch_size`` frames drawn uniformly with replacement (jit-able); see :func:`gather_frames`."""
    idx = jax.random.randint(rng, (batch_size,), 0, data.state.shape[0])
    return gather_frames(data, idx, horizon)
