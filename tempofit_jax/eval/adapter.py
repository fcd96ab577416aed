"""Env observations <-> the model's ``Observation``; model action chunks -> env actions.

Everything here is jnp and jit-safe (it runs inside batched rollouts and the train step).

Prompt: exactly what ``models.tokenizer.PaligemmaTokenizer`` builds (openpi's format), but
assembled inside jit from independently tokenized pieces (``tests/test_eval_adapter.py`` checks
the two agree token for token):

  π0.5 (``discrete_state_input``): ``<bos> + encode("Task: {text}, State: {s_1} ... {s_D};\nAction: ")``
    1. the task segment ``<bos> + encode("Task: {text}, State:")`` -- what the env puts in
       ``obs["tokens"]`` / ``obs["token_mask"]`` when built with :func:`task_tokenizer`
       (left-aligned, padded with 0 / False),
    2. one piece ``encode(" {d}")`` per state dim, d = the normalized state digitized into 256
       bins over [-1, 1] (openpi's ``np.digitize(x, linspace(-1, 1, 257)[:-1]) - 1``, so -1 ... 255),
       from a table,
    3. the fixed suffix ``encode(";\nAction: ")``.
  π0: the task segment ``<bos> + encode(text) + encode("\n")`` alone.

SentencePiece pre-splits at whitespace, digits and script changes, so the pieces tokenize as
the whole string does. The pieces are packed left-aligned into ``max_token_len`` slots; the mask
marks the filled ones. :meth:`Adapter.check_prompt_fits` proves on the host that the longest
prompt fits (nothing is ever truncated).

Shapes: B batch, H = W image size, Ds env state (proprio) dim, Da env action dim, AD model
action dim (>= Da, >= Ds; padded with zeros), AH horizon, T env token length, P = max_token_len.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from tempofit_jax.config import Pi0Config
from tempofit_jax.models.pi0 import Observation
from tempofit_jax.train.normalize import NormStats, normalize, unnormalize

Encode = Callable[[str], Sequence[int]]
N_STATE_BINS = 256
SUFFIX_TEXT = ";\nAction: "


def clean_text(text: str) -> str:
    """openpi's prompt cleaning: strip, underscores and newlines to spaces."""
    return text.strip().replace("_", " ").replace("\n", " ")


def task_segment_ids(encode: Encode, bos_id: int, text: str, *, discrete_state: bool) -> list[int]:
    """Token ids of the task segment (see module docstring)."""
    if discrete_state:
        return [int(bos_id)] + [int(i) for i in encode(f"Task: {clean_text(text)}, State:")]
    return [int(bos_id)] + [int(i) for i in encode(clean_text(text))] + [int(i) for i in encode("\n")]


def task_tokenizer(encode: Encode, bos_id: int, length: int, *, discrete_state: bool = True):
    """An ``Env`` tokenizer: ``text -> (int32 [length], bool [length])`` of the task segment.

    Raises ValueError if a segment is longer than ``length`` (EnvConfig.token_len).
    """

    def tok(text: str):
        ids = task_segment_ids(encode, bos_id, text, discrete_state=discrete_state)
        if len(ids) > length:
            raise ValueError(f"task tokenizer: {text!r} needs {len(ids)} tokens > token_len={length}")
        out = np.zeros((length,), np.int32)
        out[: len(ids)] = ids
        return out, np.arange(length) < len(ids)

    return tok


def discretize_state(x: jax.Array) -> jax.Array:
    """Normalized state [..., D] -> int32 bins in [-1, 255] (openpi's formula: x < -1 gives -1,
    x >= 1 - 2/256 gives 255)."""
    bins = jnp.linspace(-1.0, 1.0, N_STATE_BINS + 1)[:-1]
    return (jnp.digitize(x, bins) - 1).astype(jnp.int32)


@dataclasses.dataclass(frozen=True)
class StatePromptTable:
    """Token pieces for the state bins and the suffix (host numpy, tiny).

    digits: int32 [257, Ld], row d + 1 = ids of ``encode(" {d}")`` for bin d in [-1, 255],
    left-aligned; digit_len: int32 [257]; suffix: int32 [Ls].
    """

    digits: np.ndarray
    digit_len: np.ndarray
    suffix: np.ndarray

    @classmethod
    def from_encoder(cls, encode: Encode) -> "StatePromptTable":
        pieces = [[int(i) for i in encode(f" {d}")] for d in range(-1, N_STATE_BINS)]
        if any(len(p) == 0 for p in pieces):
            raise ValueError("StatePromptTable: the tokenizer encodes some state bin to no tokens")
        ld = max(len(p) for p in pieces)
        digits = np.zeros((N_STATE_BINS + 1, ld), np.int32)
        for d, p in enumerate(pieces):
            digits[d, : len(p)] = p
        suffix = np.asarray([int(i) for i in encode(SUFFIX_TEXT)], np.int32)
        return cls(digits, np.asarray([len(p) for p in pieces], np.int32), suffix)

    def max_len(self, segment_len: int, state_dim: int) -> int:
        return int(segment_len + state_dim * self.digit_len.max() + self.suffix.shape[0])


def pack_pieces(pieces: Sequence[tuple[jax.Array, jax.Array]], out_len: int) -> tuple[jax.Array, jax.Array]:
    """Left-pack variable-length pieces into ``out_len`` slots.

    pieces: (ids int32 [B, Li], n [B]) with the piece's valid ids first. Returns
    (tokens int32 [B, out_len] zero-padded, mask bool [B, out_len]). Ids past ``out_len`` are
    dropped -- callers guarantee they fit (:meth:`Adapter.check_prompt_fits`).
    """
    b = pieces[0][0].shape[0]
    out = jnp.zeros((b, out_len), jnp.int32)
    offset = jnp.zeros((b,), jnp.int32)
    rows = jnp.arange(b)[:, None]
    for ids, n in pieces:
        j = jnp.arange(ids.shape[1])[None, :]
        dest = jnp.where(j < n[:, None], offset[:, None] + j, out_len)  # out_len = dropped
        out = out.at[rows, dest].set(ids.astype(jnp.int32), mode="drop")
        offset = offset + n
    mask = jnp.arange(out_len)[None, :] < offset[:, None]
    return out, mask


@dataclasses.dataclass(frozen=True)
class Adapter:
    """Env <-> model conversion for one model config and one set of norm stats.

    Attributes:
      model: the model config (cameras, image size, action dim, horizon, prompt length).
      norm: action / state statistics (env units) of the training demos.
      env_cameras: env camera names, mapped in order onto ``model.camera_names``.
      prompt: digit/suffix pieces (required iff ``model.discrete_state_input``).
    """

    model: Pi0Config
    norm: NormStats
    env_cameras: tuple[str, ...] = ("base", "wrist")
    prompt: StatePromptTable | None = None

    def __post_init__(self):
        if len(self.env_cameras) != len(self.model.camera_names):
            raise ValueError(f"Adapter: env cameras {self.env_cameras} do not map onto the model's "
                             f"{self.model.camera_names}")
        if self.model.discrete_state_input and self.prompt is None:
            raise ValueError("Adapter: the model takes the state as prompt text; pass prompt=StatePromptTable")
        for what, dim in (("state", self.norm.state.dim), ("actions", self.norm.actions.dim)):
            if dim > self.model.action_dim:
                raise ValueError(f"Adapter: env {what} dim {dim} > model action_dim {self.model.action_dim}")

    @property
    def env_action_dim(self) -> int:
        return self.norm.actions.dim

    def check_prompt_fits(self, token_mask: np.ndarray) -> None:
        """Host check that every task segment (rows of ``token_mask`` [N, T]) plus the state
        text fits ``max_token_len``; raises ValueError with the lengths otherwise."""
        seg = int(np.asarray(token_mask).sum(-1).max())
        need = self.prompt.max_len(seg, self.norm.state.dim) if self.model.discrete_state_input else seg
        if need > self.model.max_token_len:
            raise ValueError(f"prompt needs up to {need} tokens (task segment {seg} + state + suffix) "
                             f"> max_token_len={self.model.max_token_len}")

    # ------------------------------------------------------------------ observations
    def _pad(self, x):
        pad = self.model.action_dim - x.shape[-1]
        return jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, pad)])

    def prompt_tokens(self, tokens, token_mask, state_norm):
        """(tokens [B,T], mask [B,T], normalized state [B,Ds]) -> ([B,P] int32, [B,P] bool)."""
        p = self.model.max_token_len
        seg = (jnp.asarray(tokens, jnp.int32), jnp.sum(token_mask, -1).astype(jnp.int32))
        if not self.model.discrete_state_input:
            return pack_pieces([seg], p)
        d = discretize_state(state_norm) + 1  # [B,Ds] table rows
        digits, dlen = jnp.asarray(self.prompt.digits), jnp.asarray(self.prompt.digit_len)
        pieces = [seg] + [(digits[d[:, i]], dlen[d[:, i]]) for i in range(d.shape[1])]
        b = d.shape[0]
        suf = jnp.broadcast_to(jnp.asarray(self.prompt.suffix), (b, self.prompt.suffix.shape[0]))
        pieces.append((suf, jnp.full((b,), suf.shape[1], jnp.int32)))
        return pack_pieces(pieces, p)

    def observation(self, images: dict, proprio, tokens, token_mask) -> Observation:
        """Env batch -> ``Observation``.

        images: {env_cam: uint8 [B,H,W,3]}; proprio: [B,Ds] env units; tokens / token_mask:
        [B,T] the task segment. Images -> float32 x/255*2-1, all cameras valid, state
        normalized and zero-padded to AD.
        """
        size = self.model.siglip.image_size
        imgs, masks = {}, {}
        for env_cam, cam in zip(self.env_cameras, self.model.camera_names):
            if env_cam not in images:
                raise ValueError(f"Adapter.observation: env images lack camera {env_cam!r} (got {sorted(images)})")
            im = images[env_cam]
            if im.dtype != jnp.uint8 or im.ndim != 4 or im.shape[1:] != (size, size, 3):
                raise ValueError(f"Adapter.observation: images[{env_cam!r}] must be uint8 [B,{size},{size},3] "
                                 f"(the model's image size), got {im.dtype} {tuple(im.shape)}")
            imgs[cam] = im.astype(jnp.float32) / 255.0 * 2.0 - 1.0
            masks[cam] = jnp.ones((im.shape[0],), jnp.bool_)
        state = normalize(proprio, self.norm.state, self.norm.mode)
        tok, mask = self.prompt_tokens(tokens, token_mask, state)
        return Observation(images=imgs, image_masks=masks, state=self._pad(state),
                           tokenized_prompt=tok, tokenized_prompt_mask=mask)

    def env_observation(self, obs: dict) -> Observation:
        """A batched env ``obs`` dict (``EnvState.obs`` under vmap) -> ``Observation``."""
        for key in ("images", "proprio", "tokens", "token_mask"):
            if key not in obs:
                raise ValueError(f"Adapter.env_observation: obs lacks {key!r} (got {sorted(obs)}); "
                                 "build the Env with tokenizer=task_tokenizer(...)")
        return self.observation(obs["images"], obs["proprio"], obs["tokens"], obs["token_mask"])

    # ------------------------------------------------------------------ actions
    def actions_to_model(self, actions):
        """Env-unit chunk [B,AH,Da] -> normalized, zero-padded [B,AH,AD] (training targets)."""
        return self._pad(normalize(actions, self.norm.actions, self.norm.mode))

    def actions_to_env(self, actions):
        """Model chunk [B,AH,AD] -> env units [B,AH,Da], clipped to the env's [-1, 1]."""
        if actions.shape[-1] != self.model.action_dim:
            raise ValueError(f"Adapter.actions_to_env: expected [..., {self.model.action_dim}], got {actions.shape}")
        cut = actions[..., : self.env_action_dim]
        return jnp.clip(unnormalize(cut, self.norm.actions, self.norm.mode), -1.0, 1.0)

    def train_batch(self, frames: dict) -> dict:
        """A ``train.data.gather_frames`` batch -> {"obs": Observation, "actions": [B,AH,AD]}."""
        obs = self.observation(frames["images"], frames["state"], frames["tokens"], frames["token_mask"])
        return {"obs": obs, "actions": self.actions_to_model(frames["actions"])}
