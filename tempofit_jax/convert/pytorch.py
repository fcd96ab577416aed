"""openpi-PyTorch / LeRobot ``model.safetensors`` <-> our params.

Names and layouts follow openpi's ``examples/convert_jax_model_to_pytorch.py`` and its
``PI0Pytorch`` / ``PaliGemmaWithExpertModel`` (transformers 4.53 module tree):

* every stacked ``[L, ...]`` leaf is split into per-layer tensors ``...layers.{i}...``;
* Dense kernels ``[in, out]`` become ``nn.Linear`` weights ``[out, in]`` (transposed);
* Gemma ``q_einsum [L,N,D,H]`` -> ``q_proj.weight [N*H, D]``; ``kv_einsum [L,2,K,D,H]`` ->
  ``k_proj.weight`` / ``v_proj.weight [K*H, D]``; ``attn_vec_einsum [L,N,H,D]`` ->
  ``o_proj.weight [D, N*H]``; ``gating_einsum [L,2,D,F]`` -> ``gate_proj`` / ``up_proj [F, D]``;
* SigLIP ``query/key/value kernel [L,W,N,H]`` -> ``[N*H, W]``, their biases ``[N*H]``,
  ``out kernel [L,N,H,W]`` -> ``[W, N*H]``, patch ``[P,P,C,W]`` -> ``[W,C,P,P]``,
  ``pos_embedding [1,S,W]`` -> ``[S, W]``;
* the action expert is ``gemma_expert.model``; its π0.5 adaRMSNorm ``Dense_0`` becomes
  ``input_layernorm.dense`` / ``post_attention_layernorm.dense`` / ``norm.dense`` (no ``weight``).

Token embedding: PaliGemma ties ``lm_head.weight`` to ``embed_tokens.weight``; openpi's
converter (``safetensors.torch.save_model``) keeps only ``paligemma.lm_head.weight``, openpi's
training ``save_model`` only ``...embed_tokens.weight``. Both are read (equal if both present);
``lm_head`` is written by default. ``gemma_expert.lm_head.weight`` is an unused parameter of the
PyTorch model: ignored when read, written as zeros (``include_unused``) so that the file has
the PyTorch model's full key set. LeRobot files prefix every key with ``model.``: detected when
read, chosen with ``key_prefix`` when written.

Going back needs head sizes that the 2-D PyTorch weights do not show: ``TorchDims`` (defaults
are the real π0 / π0.5 models; use ``TorchDims.from_config`` or ``from_params`` otherwise).
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, Literal

import numpy as np

from tempofit_jax.convert.atomic import atomic_path
from tempofit_jax.convert.dtypes import cast_leaf, resolve_dtype
from tempofit_jax.convert.safetensors_io import SafetensorsReader, write_safetensors
from tempofit_jax.convert.tree import ConversionError, as_flat, unflatten

VIT = "paligemma_with_expert.paligemma.model.vision_tower.vision_model"
PALIGEMMA = "paligemma_with_expert.paligemma"
LM = "paligemma_with_expert.paligemma.model.language_model"
EXPERT = "paligemma_with_expert.gemma_expert.model"
EMBED_KEY = f"{LM}.embed_tokens.weight"
LM_HEAD_KEY = f"{PALIGEMMA}.lm_head.weight"
EXPERT_LM_HEAD_KEY = "paligemma_with_expert.gemma_expert.lm_head.weight"
LEROBOT_PREFIX = "model."
PROJECTIONS = ("state_proj", "action_in_proj", "action_out_proj", "action_time_mlp_in", "action_time_mlp_out",
               "time_mlp_in", "time_mlp_out")
_IMG = "PaliGemma/img"
_BLOCK = "PaliGemma/img/Transformer/encoderblock"
_LLM = "PaliGemma/llm"


@dataclasses.dataclass(frozen=True)
class TorchDims:
    """Head sizes needed to rebuild the per-head einsum layouts from PyTorch's 2-D weights."""

    llm_head_dim: int = 256
    expert_head_dim: int = 256
    siglip_num_heads: int = 16

    @classmethod
    def from_config(cls, config: Any) -> "TorchDims":
        """From a ``tempofit_jax.config.Pi0Config``."""
        return cls(config.paligemma.head_dim, config.action_expert.head_dim, config.siglip.num_heads)

    @classmethod
    def from_params(cls, params: dict[str, Any]) -> "TorchDims":
        """From a param tree (nested or flat) or an expected tree of ShapeDtypeStructs."""
        flat = as_flat(params)
        try:
            return cls(int(flat[f"{_LLM}/layers/attn/q_einsum/w"].shape[-1]),
                       int(flat[f"{_LLM}/layers/attn/q_einsum_1/w"].shape[-1]),
                       int(flat[f"{_BLOCK}/MultiHeadDotProductAttention_0/query/kernel"].shape[2]))
        except KeyError as e:
            raise ConversionError(f"TorchDims.from_params: the tree has no {e} to read head sizes from") from e


# --- per-tensor layout changes: fwd (ours slice -> torch) and inv (torch -> ours slice) -------------

@dataclasses.dataclass(frozen=True)
class Op:
    kind: str
    n: int = 0  # head_dim for Gemma ops, num_heads for SigLIP ops

    def fwd(self, x: np.ndarray) -> np.ndarray:
        k = self.kind
        if k == "id":
            return x
        if k == "T":
            return x.T
        if k in ("q", "kv"):  # [N,D,H] -> [N*H, D]
            return x.transpose(0, 2, 1).reshape(-1, x.shape[1])
        if k == "o":  # [N,H,D] -> [D, N*H]
            return x.reshape(-1, x.shape[-1]).T
        if k == "vit_w":  # [W,N,H] -> [N*H, W]
            return x.reshape(x.shape[0], -1).T
        if k == "vit_b":  # [N,H] -> [N*H]
            return x.reshape(-1)
        if k == "vit_o":  # [N,H,W] -> [W, N*H]
            return x.reshape(-1, x.shape[-1]).T
        if k == "patch":  # [P,P,C,W] -> [W,C,P,P]
            return x.transpose(3, 2, 0, 1)
        if k == "pos":  # [1,S,W] -> [S,W]
            return x.reshape(x.shape[1], x.shape[2])
        raise AssertionError(k)

    def fwd_shape(self, s: tuple[int, ...]) -> tuple[int, ...]:
        k = self.kind
        return {"id": lambda: s, "T": lambda: s[::-1], "q": lambda: (s[0] * s[2], s[1]),
                "kv": lambda: (s[0] * s[2], s[1]), "o": lambda: (s[2], s[0] * s[1]),
                "vit_w": lambda: (s[1] * s[2], s[0]), "vit_b": lambda: (s[0] * s[1],),
                "vit_o": lambda: (s[2], s[0] * s[1]), "patch": lambda: (s[3], s[2], s[0], s[1]),
                "pos": lambda: (s[1], s[2])}[k]()

    def inv(self, t: np.ndarray, key: str) -> np.ndarray:
        k, n = self.kind, self.n
        want_ndim = {"id": None, "T": 2, "q": 2, "kv": 2, "o": 2, "vit_w": 2, "vit_b": 1, "vit_o": 2,
                     "patch": 4, "pos": 2}[k]
        if want_ndim is not None and t.ndim != want_ndim:
            raise ConversionError(f"{key}: expected a {want_ndim}-D tensor, found shape {t.shape}")
        if k == "id":
            return t
        if k == "T":
            return t.T
        if k == "patch":
            return t.transpose(2, 3, 1, 0)
        if k == "pos":
            return t[None]
        axis = {"q": 0, "kv": 0, "o": 1, "vit_w": 0, "vit_b": 0, "vit_o": 1}[k]
        if t.shape[axis] % n:
            what = "head_dim" if k in ("q", "kv", "o") else "num_heads"
            raise ConversionError(f"{key}: axis {axis} of shape {t.shape} is not a multiple of {what}={n} "
                                  "(wrong TorchDims / --config?)")
        if k in ("q", "kv"):  # [N*H, D] -> [N,D,H]
            return t.reshape(-1, n, t.shape[1]).transpose(0, 2, 1)
        if k == "o":  # [D, N*H] -> [N,H,D]
            return t.T.reshape(-1, n, t.shape[0])
        if k == "vit_w":  # [N*H, W] -> [W,N,H]
            return t.T.reshape(t.shape[1], n, -1)
        if k == "vit_b":
            return t.reshape(n, -1)
        return t.T.reshape(n, -1, t.shape[0])  # vit_o: [W, N*H] -> [N,H,W]


@dataclasses.dataclass(frozen=True)
class Piece:
    """One PyTorch tensor = ``op.fwd(ours[path][index])``."""

    torch_key: str
    path: str
    index: tuple[int, ...]
    op: Op


def build_pieces(*, vit_depth: int, llm_depth: int, pi05: bool, projections: Iterable[str],
                 dims: TorchDims) -> list[Piece]:
    """The full list of pieces of a π0 (``pi05=False``) or π0.5 model, in file order."""
    ps: list[Piece] = []
    add = lambda key, path, index, op: ps.append(Piece(key, path, tuple(index), op))  # noqa: E731
    ID, T = Op("id"), Op("T")
    add(f"{VIT}.embeddings.patch_embedding.weight", f"{_IMG}/embedding/kernel", (), Op("patch"))
    add(f"{VIT}.embeddings.patch_embedding.bias", f"{_IMG}/embedding/bias", (), ID)
    add(f"{VIT}.embeddings.position_embedding.weight", f"{_IMG}/pos_embedding", (), Op("pos"))
    heads = dims.siglip_num_heads
    for i in range(vit_depth):
        base = f"{VIT}.encoder.layers.{i}"
        for ln, torch_ln in (("LayerNorm_0", "layer_norm1"), ("LayerNorm_1", "layer_norm2")):
            add(f"{base}.{torch_ln}.weight", f"{_BLOCK}/{ln}/scale", (i,), ID)
            add(f"{base}.{torch_ln}.bias", f"{_BLOCK}/{ln}/bias", (i,), ID)
        for dense, fc in (("Dense_0", "fc1"), ("Dense_1", "fc2")):
            add(f"{base}.mlp.{fc}.weight", f"{_BLOCK}/MlpBlock_0/{dense}/kernel", (i,), T)
            add(f"{base}.mlp.{fc}.bias", f"{_BLOCK}/MlpBlock_0/{dense}/bias", (i,), ID)
        att = f"{_BLOCK}/MultiHeadDotProductAttention_0"
        for name, proj in (("query", "q_proj"), ("key", "k_proj"), ("value", "v_proj")):
            add(f"{base}.self_attn.{proj}.weight", f"{att}/{name}/kernel", (i,), Op("vit_w", heads))
            add(f"{base}.self_attn.{proj}.bias", f"{att}/{name}/bias", (i,), Op("vit_b", heads))
        add(f"{base}.self_attn.out_proj.weight", f"{att}/out/kernel", (i,), Op("vit_o", heads))
        add(f"{base}.self_attn.out_proj.bias", f"{att}/out/bias", (i,), ID)
    add(f"{VIT}.post_layernorm.weight", f"{_IMG}/Transformer/encoder_norm/scale", (), ID)
    add(f"{VIT}.post_layernorm.bias", f"{_IMG}/Transformer/encoder_norm/bias", (), ID)
    add(f"{PALIGEMMA}.model.multi_modal_projector.linear.weight", f"{_IMG}/head/kernel", (), T)
    add(f"{PALIGEMMA}.model.multi_modal_projector.linear.bias", f"{_IMG}/head/bias", (), ID)
    add(EMBED_KEY, f"{_LLM}/embedder/input_embedding", (), ID)
    for expert, (root, sfx, hd) in enumerate(((LM, "", dims.llm_head_dim), (EXPERT, "_1", dims.expert_head_dim))):
        ada = pi05 and expert == 1
        for i in range(llm_depth):
            base = f"{root}.layers.{i}"
            add(f"{base}.self_attn.q_proj.weight", f"{_LLM}/layers/attn/q_einsum{sfx}/w", (i,), Op("q", hd))
            add(f"{base}.self_attn.k_proj.weight", f"{_LLM}/layers/attn/kv_einsum{sfx}/w", (i, 0), Op("kv", hd))
            add(f"{base}.self_attn.v_proj.weight", f"{_LLM}/layers/attn/kv_einsum{sfx}/w", (i, 1), Op("kv", hd))
            add(f"{base}.self_attn.o_proj.weight", f"{_LLM}/layers/attn/attn_vec_einsum{sfx}/w", (i,), Op("o", hd))
            add(f"{base}.mlp.gate_proj.weight", f"{_LLM}/layers/mlp{sfx}/gating_einsum", (i, 0), T)
            add(f"{base}.mlp.up_proj.weight", f"{_LLM}/layers/mlp{sfx}/gating_einsum", (i, 1), T)
            add(f"{base}.mlp.down_proj.weight", f"{_LLM}/layers/mlp{sfx}/linear", (i,), T)
            for norm, torch_norm in (("pre_attention_norm", "input_layernorm"),
                                     ("pre_ffw_norm", "post_attention_layernorm")):
                if ada:
                    add(f"{base}.{torch_norm}.dense.weight", f"{_LLM}/layers/{norm}{sfx}/Dense_0/kernel", (i,), T)
                    add(f"{base}.{torch_norm}.dense.bias", f"{_LLM}/layers/{norm}{sfx}/Dense_0/bias", (i,), ID)
                else:
                    add(f"{base}.{torch_norm}.weight", f"{_LLM}/layers/{norm}{sfx}/scale", (i,), ID)
        if ada:
            add(f"{root}.norm.dense.weight", f"{_LLM}/final_norm{sfx}/Dense_0/kernel", (), T)
            add(f"{root}.norm.dense.bias", f"{_LLM}/final_norm{sfx}/Dense_0/bias", (), ID)
        else:
            add(f"{root}.norm.weight", f"{_LLM}/final_norm{sfx}/scale", (), ID)
    for name in projections:
        if name not in PROJECTIONS:
            raise ConversionError(f"unknown projection module {name!r}; known: {PROJECTIONS}")
        add(f"{name}.weight", f"{name}/kernel", (), T)
        add(f"{name}.bias", f"{name}/bias", (), ID)
    return ps


# --- ours -> safetensors ----------------------------------------------------------------------------

def _pieces_for_ours(flat: dict[str, Any]) -> list[Piece]:
    shape = lambda p: tuple(flat[p].shape) if p in flat else None  # noqa: E731
    q = shape(f"{_LLM}/layers/attn/q_einsum/w")
    blk = shape(f"{_BLOCK}/LayerNorm_0/scale")
    if q is None or blk is None:
        raise ConversionError("params lack PaliGemma/llm/layers/attn/q_einsum/w or the SigLIP encoderblock: "
                              "not a π0 / π0.5 param tree")
    pi05 = f"{_LLM}/final_norm_1/Dense_0/kernel" in flat
    projections = [p for p in PROJECTIONS if f"{p}/kernel" in flat]
    pieces = build_pieces(vit_depth=blk[0], llm_depth=q[0], pi05=pi05, projections=projections,
                          dims=TorchDims.from_params(flat))
    covered = {p.path for p in pieces}
    extra, missing = sorted(set(flat) - covered), sorted(covered - set(flat))
    if extra or missing:
        raise ConversionError(f"params do not form a π0{'.5' if pi05 else ''} tree: missing keys {missing}, "
                              f"unexpected keys {extra}")
    return pieces


def torch_specs(params: dict[str, Any], *, dtype: str | None = None, key_prefix: str = "",
                tied_embedding: Literal["lm_head", "embed_tokens"] = "lm_head", include_unused: bool = True
                ) -> list[tuple[str, tuple[int, ...], np.dtype, Piece | None]]:
    """``(key, shape, dtype, piece)`` of every tensor ``save_torch_params`` writes, in file order.

    Works on shapes only: ``params`` may hold arrays or ``jax.ShapeDtypeStruct``s. ``piece`` is
    None for the unused ``gemma_expert.lm_head.weight`` (written as zeros).
    """
    if tied_embedding not in ("lm_head", "embed_tokens"):
        raise ValueError(f"tied_embedding: expected 'lm_head' or 'embed_tokens', got {tied_embedding!r}")
    flat = as_flat(params)
    target = resolve_dtype(dtype)
    specs: list[tuple[str, tuple[int, ...], np.dtype, Piece | None]] = []
    for p in _pieces_for_ours(flat):
        key = LM_HEAD_KEY if (p.torch_key == EMBED_KEY and tied_embedding == "lm_head") else p.torch_key
        leaf = flat[p.path]
        specs.append((key_prefix + key, p.op.fwd_shape(tuple(leaf.shape[len(p.index):])),
                      target or np.dtype(leaf.dtype), p))
    if include_unused:
        embed = flat[f"{_LLM}/embedder/input_embedding"]
        width = flat[f"{_LLM}/layers/attn/q_einsum_1/w"].shape[2]
        specs.append((key_prefix + EXPERT_LM_HEAD_KEY, (embed.shape[0], width), target or np.dtype(embed.dtype), None))
    return specs


def save_torch_params(params: dict[str, Any], path: str | os.PathLike, *, dtype: str | None = None,
                      key_prefix: str = "", tied_embedding: Literal["lm_head", "embed_tokens"] = "lm_head",
                      include_unused: bool = True, force: bool = False,
                      progress: Callable[[Iterable], Iterable] = lambda x: x) -> Path:
    """Write our params as an openpi-PyTorch ``model.safetensors`` file, tensor by tensor.

    Args:
      params: nested (or flat) param dict of NumPy or JAX arrays.
      path: destination ``*.safetensors`` file; any other name becomes a new directory holding
        ``model.safetensors`` (openpi's converted-checkpoint layout).
      dtype: "float32" / "bfloat16" (None: keep each leaf's dtype).
      key_prefix: "" (openpi) or "model." (LeRobot).
      tied_embedding: the name the token embedding is stored under.
      include_unused: also write ``gemma_expert.lm_head.weight`` (zeros, [vocab, expert width]).

    Peak memory: the input params plus one output tensor.
    """
    flat = as_flat(params)
    target = resolve_dtype(dtype)
    specs = torch_specs(flat, dtype=dtype, key_prefix=key_prefix, tied_embedding=tied_embedding,
                        include_unused=include_unused)
    by_key = {key: (shape, dt, piece) for key, shape, dt, piece in specs}

    def produce(key: str) -> np.ndarray:
        shape, dt, p = by_key[key]
        if p is None:
            return np.zeros(shape, dt)
        return cast_leaf(p.op.fwd(np.asarray(flat[p.path])[p.index]), target, path=p.path)

    header = [(key, shape, dt) for key, shape, dt, _ in specs]
    dst = Path(path)
    with atomic_path(dst, force=force) as tmp:
        if dst.suffix == ".safetensors":
            write_safetensors(tmp, header, produce, metadata={"format": "pt"}, progress=progress)
        else:
            tmp.mkdir()
            write_safetensors(tmp / "model.safetensors", header, produce, metadata={"format": "pt"},
                              progress=progress)
    return dst


# --- safetensors -> ours ----------------------------------------------------------------------------

def _layer_count(keys: Iterable[str], root: str) -> int:
    pat = re.compile(re.escape(root) + r"\.layers\.(\d+)\.")
    idx = {int(m.group(1)) for k in keys if (m := pat.match(k))}
    if not idx:
        raise ConversionError(f"no tensors named {root}.layers.<i>.* found: not an openpi-PyTorch π0 checkpoint")
    if idx != set(range(len(idx))):
        raise ConversionError(f"{root}.layers: layer indices {sorted(idx)} are not 0..{len(idx) - 1}")
    return len(idx)


def load_torch_params(path: str | os.PathLike, *, dims: TorchDims = TorchDims(), dtype: str | None = None,
                      progress: Callable[[Iterable], Iterable] = lambda x: x) -> dict[str, Any]:
    """Read an openpi-PyTorch / LeRobot safetensors checkpoint as our nested param dict (NumPy).

    ``path``: a ``.safetensors`` file, a directory with ``model.safetensors`` or a sharded index.
    Every tensor must be accounted for: an unknown key, a missing key or a wrong shape is a
    ConversionError naming it. Peak memory: the output params plus one tensor (files are mmapped).
    """
    reader = SafetensorsReader(path)
    raw_keys = reader.keys()
    prefix = LEROBOT_PREFIX if raw_keys and all(k.startswith(LEROBOT_PREFIX) for k in raw_keys) else ""
    keys = {k[len(prefix):]: k for k in raw_keys}
    get = lambda k: reader.get(keys[k])  # noqa: E731
    target = resolve_dtype(dtype)
    ignored = {EXPERT_LM_HEAD_KEY}
    if EMBED_KEY not in keys:
        if LM_HEAD_KEY not in keys:
            raise ConversionError(f"{path}: missing key {EMBED_KEY!r} (nor its tied alias {LM_HEAD_KEY!r})")
        keys[EMBED_KEY] = keys.pop(LM_HEAD_KEY)
    elif LM_HEAD_KEY in keys:
        if not np.array_equal(get(EMBED_KEY), get(LM_HEAD_KEY)):
            raise ConversionError(f"{path}: {EMBED_KEY!r} and {LM_HEAD_KEY!r} are tied in PaliGemma but differ here")
        ignored.add(LM_HEAD_KEY)
    pi05 = f"{EXPERT}.norm.dense.weight" in keys
    projections = [p for p in PROJECTIONS if f"{p}.weight" in keys]
    pieces = build_pieces(vit_depth=_layer_count(keys, f"{VIT}.encoder"), llm_depth=_layer_count(keys, LM),
                          pi05=pi05, projections=projections, dims=dims)
    wanted = {p.torch_key for p in pieces}
    extra = sorted(set(keys) - wanted - ignored)
    missing = sorted(wanted - set(keys))
    if extra or missing:
        raise ConversionError(f"{path}: tensors do not match the openpi-PyTorch π0{'.5' if pi05 else ''} layout: "
                              f"missing keys {missing[:10]}{' ...' if len(missing) > 10 else ''}, "
                              f"unexpected keys {extra[:10]}{' ...' if len(extra) > 10 else ''}")
    if _layer_count(keys, EXPERT) != _layer_count(keys, LM):
        raise ConversionError(f"{path}: the action expert and the language model have different depths")
    groups: dict[str, list[Piece]] = {}
    for p in pieces:
        groups.setdefault(p.path, []).append(p)
    out: dict[str, np.ndarray] = {}
    for path_ours, group in progress(list(groups.items())):
        lead = tuple(max(p.index[a] for p in group) + 1 for a in range(len(group[0].index)))
        buf = None
        for p in group:
            t = p.op.inv(get(p.torch_key), prefix + p.torch_key)
            if buf is None:
                buf = np.empty(lead + t.shape, dtype=target or t.dtype)
                sub_shape = t.shape
            elif t.shape != sub_shape:
                raise ConversionError(f"{path}: {prefix + p.torch_key} has shape {p.op.fwd_shape(t.shape)}, "
                                      f"expected {p.op.fwd_shape(sub_shape)} like the other layers of {path_ours}")
            if target is None and t.dtype != buf.dtype:
                raise ConversionError(f"{path}: {prefix + p.torch_key} is {t.dtype} but other tensors of "
                                      f"{path_ours} are {buf.dtype}; pass dtype= to cast")
            buf[p.index] = cast_leaf(t, target, path=prefix + p.torch_key)
            del t
        out[path_ours] = buf
    return unflatten(out)
