"""Configs as data: frozen dataclasses and a registry of named configs.

Sections:
  * TempoFit (memory) config                      -- ``TempoFitConfig``
  * Model configs (SigLIP / Gemma / Pi0) and their registry -- below it
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

# ---------------------------------------------------------------------------------------------
# TempoFit
# ---------------------------------------------------------------------------------------------

Retrieval = Literal["kk", "qk"]
Injection = Literal["residual_norm", "residual", "concat"]
Store = Literal["raw", "fused"]
RetrievalImpl = Literal["dense", "online"]
WriteOn = Literal["call", "act"]
Load = Literal["kv", "k", "v"]


def default_memory_layers(depth: int) -> tuple[int, ...]:
    """The default "intermediate" layer subset for a decoder of ``depth`` layers.

    The paper does not list its layers; its ablation says memory in the *upper* half hurts most
    (π0.5, LIBERO-Long: layers 9-17 -> 59.8 %), all layers hurt (74.2 %), the whole lower half
    hurts mildly (89.4 %), and a few intermediate layers help (96.6 %). Upper layers shape the
    prefix cache that the action expert reads directly, so a perturbation there reaches the
    actions almost unfiltered; the first layers are still close to per-token perception. We
    therefore take the upper part of the lower half, ``[round(depth/4), depth//2)``: layers 4-8
    for π0.5's 18 layers, 3-5 for a 12-layer model.
    """
    if depth < 2:
        raise ValueError(f"default_memory_layers: depth must be >= 2, got {depth}")
    lo = max(0, round(depth / 4))
    hi = max(lo + 1, depth // 2)
    return tuple(range(lo, hi))


@dataclasses.dataclass(frozen=True)
class TempoFitConfig:
    """Every switch of the TempoFit method and its ablations (see ``shared/TEMPOFIT.md``).

    Attributes:
      enabled: False gives the memoryless policy (no memory state is kept at all).
      layers: decoder layer indices that carry memory. ``None`` = ``default_memory_layers(depth)``
        of the model the config is used with (resolve with :meth:`resolved_layers`).
      capacity: C, number of past frames (policy calls) held per episode (FIFO).
      beta: FGTB decay strength β. Default 0.25: with one KV head the ALiBi slope is 2^-8 and
        α_S = S (≈ 1000 prefix tokens at full size), so one frame of gap costs ≈ 0.25·1000/256
        ≈ 1 logit (weight ratio e^-1 per frame): recent frames dominate but a frame 4-8 steps
        back is still reachable when its content matches much better. β is swept in the eval.
      alpha_s: α_S, maps frame gaps to token scale. ``None`` = S, the prefix length.
      retrieval: ``"kk"`` current keys query history keys (the paper); ``"qk"`` current queries.
      fgtb: add the Frame-Gap Temporal Bias to the retrieval logits.
      injection: ``"residual_norm"`` (K+K_ctx rescaled to ‖K‖ per token, the paper),
        ``"residual"`` (no rescaling), ``"concat"`` (retrieved context appended as extra
        attended tokens in that layer's prefix attention).
      epsilon: ε of the norm-preserving rescale, ``max(‖K~‖, ε)``.
      store: ``"raw"`` stores the frame's own pre-RoPE projections (the paper), ``"fused"`` the
        injected K~/V~ (a recurrent variant: history then carries earlier history). ``"fused"``
        needs a residual injection (with ``"concat"`` the current K/V are not modified).
      retrieval_impl: how the retrieval is computed, not what: ``"dense"`` forms the whole
        ``[S, C·S]`` weight map per KV head, ``"online"`` an online softmax over the C slots
        that holds one slot's logits at a time (same result up to float32 rounding; less
        memory at large B and C, see ``memory/retrieval.py``).
      write_every: the memory's frame rate: every policy call retrieves, but only calls
        ``t = 0, k, 2k, ...`` (per episode) are written, so the C slots span the last ``C·k``
        calls instead of ``C``. A robot that re-plans often (or an evaluation at a short
        re-planning period) keeps the same horizon of memory at the same memory and retrieval
        cost. τ stays the call index, so FGTB's gap ``|t − τ|`` is counted in calls (time), not
        in stored frames. 1 = every call (the paper).
      write_on: which calls may write (before the stride): ``"call"`` every policy call (the
        paper); ``"act"`` only calls whose chunk the rollout executes. Under a hold commitment
        (``envs.rollout.HoldCommit``) an episode that executes a committed chunk ignores the
        chunks of the calls in between; with "act" their frames (the same still view, mostly)
        are not stored either, so a hold takes one slot of the C, not one per call. Without a
        commitment every call acts and the two are the same.
      write_novelty: 0 (the paper) stores every call the stride and ``write_on`` allow; a value
        d in (0, 2] stores a frame only when it differs from the episode's newest stored frame
        by at least d: the per-token cosine distance ``1 − cos(K_t, K_last)`` of the pre-RoPE
        keys at the lowest memory layer (which no injection has touched; with ``store="fused"``
        both sides are the injected keys that layer stores), averaged over the KV heads and the
        prefix tokens valid in both (``memory.state.novelty``; an episode's first frame is always
        stored). A robot that waits, or holds still at home, then fills no slots with copies of
        one view, and the C slots keep the last C *distinct* frames instead of the last C calls.
        Not in the paper.
      gain: γ, the strength of the residual loading: ``x~ = x + γ·ctx`` before the rescale.
        1 is the paper. 0 is a **placebo**: the row keeps, retrieves and writes its memory and
        runs the whole TempoFit program, but ``x + 0·ctx`` is ``x`` and its rescale factor is set
        to 1 (``injection.residual_load``), so its K/V are the current ones bit for bit: a check
        that keeping and retrieving memory alone changes nothing, and that every paired
        difference of a TempoFit row comes from what it injects. Values between give a
        dose-response curve (a small γ is a perturbation that points where the history
        does). Residual injections only (``concat`` needs 1). Not in the paper.
      load: what the residual loading writes into: ``"kv"`` keys and values (the paper), ``"k"``
        the keys only (the history changes *where* the current tokens attend, not what they
        carry), ``"v"`` the values only (the same attention pattern carries history content).
        The side left out is the current projection bit for bit (γ = 0 there, see ``gain``).
        A dissection of what the memory does, not in the paper. Residual injections only.
    """

    enabled: bool = True
    layers: tuple[int, ...] | None = None
    capacity: int = 8
    beta: float = 0.25
    alpha_s: float | None = None
    retrieval: Retrieval = "kk"
    fgtb: bool = True
    injection: Injection = "residual_norm"
    epsilon: float = 1e-6
    store: Store = "raw"
    retrieval_impl: RetrievalImpl = "dense"
    write_every: int = 1
    write_on: WriteOn = "call"
    write_novelty: float = 0.0
    gain: float = 1.0
    load: Load = "kv"

    def __post_init__(self):
        if self.capacity < 1:
            raise ValueError(f"TempoFitConfig.capacity must be >= 1, got {self.capacity}")
        if not isinstance(self.write_every, int) or isinstance(self.write_every, bool) or self.write_every < 1:
            raise ValueError(f"TempoFitConfig.write_every must be an int >= 1, got {self.write_every!r}")
        if (not isinstance(self.write_novelty, (int, float)) or isinstance(self.write_novelty, bool)
                or not 0.0 <= self.write_novelty <= 2.0):
            raise ValueError(f"TempoFitConfig.write_novelty must be a number in [0, 2] (a cosine distance; "
                             f"0 = store every call), got {self.write_novelty!r}")
        if (not isinstance(self.gain, (int, float)) or isinstance(self.gain, bool)
                or not math.isfinite(self.gain) or self.gain < 0):
            raise ValueError(f"TempoFitConfig.gain must be a finite number >= 0 (1 = the paper, 0 = "
                             f"placebo), got {self.gain!r}")
        if self.injection == "concat" and self.gain != 1:
            raise ValueError(f"TempoFitConfig.gain scales the residual loading; injection='concat' "
                             f"needs gain=1, got {self.gain!r}")
        if self.load not in ("kv", "k", "v"):
            raise ValueError(f"TempoFitConfig.load must be 'kv', 'k' or 'v', got {self.load!r}")
        if self.injection == "concat" and self.load != "kv":
            raise ValueError(f"TempoFitConfig.load chooses what the residual loading writes into; "
                             f"injection='concat' appends both keys and values and needs load='kv', "
                             f"got {self.load!r}")
        if self.write_on not in ("call", "act"):
            raise ValueError(f"TempoFitConfig.write_on must be 'call' or 'act', got {self.write_on!r}")
        if self.retrieval not in ("kk", "qk"):
            raise ValueError(f"TempoFitConfig.retrieval must be 'kk' or 'qk', got {self.retrieval!r}")
        if self.injection not in ("residual_norm", "residual", "concat"):
            raise ValueError(
                "TempoFitConfig.injection must be 'residual_norm', 'residual' or 'concat', "
                f"got {self.injection!r}"
            )
        if self.retrieval_impl not in ("dense", "online"):
            raise ValueError(f"TempoFitConfig.retrieval_impl must be 'dense' or 'online', got {self.retrieval_impl!r}")
        if self.store not in ("raw", "fused"):
            raise ValueError(f"TempoFitConfig.store must be 'raw' or 'fused', got {self.store!r}")
        if self.store == "fused" and self.injection == "concat":
            raise ValueError(
                "TempoFitConfig: store='fused' is undefined for injection='concat' (the current K/V "
                "are not modified); use store='raw'"
            )
        if self.beta < 0:
            raise ValueError(f"TempoFitConfig.beta must be >= 0, got {self.beta}")
        if self.epsilon <= 0:
            raise ValueError(f"TempoFitConfig.epsilon must be > 0, got {self.epsilon}")
        if self.layers is not None:
            if not isinstance(self.layers, tuple) or not all(isinstance(l, int) for l in self.layers):
                raise ValueError(f"TempoFitConfig.layers must be a tuple of ints, got {self.layers!r}")
            if len(set(self.layers)) != len(self.layers) or tuple(sorted(self.layers)) != self.layers:
                raise ValueError(
                    f"TempoFitConfig.layers must be sorted and unique, got {self.layers!r}"
                )

    @property
    def effective_beta(self) -> float:
        """The recency prior the retrieval applies: ``beta`` with FGTB on, 0 without
        (``fgtb=False`` is β 0)."""
        return float(self.beta) if self.fgtb else 0.0

    @property
    def load_sides(self) -> tuple[bool, bool]:
        """(loads the keys, loads the values) of ``load``."""
        return self.load in ("kv", "k"), self.load in ("kv", "v")

    def resolved_layers(self, depth: int) -> tuple[int, ...]:
        """The memory layers for a decoder of ``depth`` layers, validated against it."""
        layers = default_memory_layers(depth) if self.layers is None else self.layers
        bad = [l for l in layers if not 0 <= l < depth]
        if bad:
            raise ValueError(
                f"TempoFitConfig.layers {layers} has indices {bad} outside [0, {depth}) "
                f"for a decoder of depth {depth}"
            )
        if not layers:
            raise ValueError("TempoFitConfig.layers is empty; use enabled=False for no memory")
        return tuple(layers)

    def resolved_alpha_s(self, prefix_len: int) -> float:
        return float(prefix_len if self.alpha_s is None else self.alpha_s)


MEMORYLESS = TempoFitConfig(enabled=False)


# ---------------------------------------------------------------------------------------------
# Model configs (SigLIP / Gemma / Pi0) -- see below
# ---------------------------------------------------------------------------------------------

ComputeDtype = Literal["float32", "bfloat16"]
OPENPI_CAMERAS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
PALIGEMMA_VOCAB_SIZE = 257_152


def _positive(owner: str, **fields: int) -> None:
    for name, value in fields.items():
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{owner}.{name} must be a positive int, got {value!r}")


@dataclasses.dataclass(frozen=True)
class GemmaConfig:
    """One expert of the multi-expert Gemma decoder (openpi ``gemma.Config``, no LoRA)."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int

    def __post_init__(self):
        _positive("GemmaConfig", width=self.width, depth=self.depth, mlp_dim=self.mlp_dim,
                  num_heads=self.num_heads, num_kv_heads=self.num_kv_heads, head_dim=self.head_dim)
        if self.num_heads % self.num_kv_heads:
            raise ValueError(f"GemmaConfig.num_heads ({self.num_heads}) must be a multiple of "
                             f"num_kv_heads ({self.num_kv_heads})")
        if self.head_dim % 2:
            raise ValueError(f"GemmaConfig.head_dim must be even for RoPE, got {self.head_dim}")


GEMMA_2B = GemmaConfig(width=2048, depth=18, mlp_dim=16_384, num_heads=8, num_kv_heads=1, head_dim=256)
GEMMA_300M = GemmaConfig(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256)
GEMMA_DUMMY = GemmaConfig(width=64, depth=4, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16)


@dataclasses.dataclass(frozen=True)
class SigLIPConfig:
    """SigLIP ViT (big_vision, ``pool_type="none"``, learned position embedding, pre-LN).

    ``image_size`` is the (square) input resolution; each camera gives
    ``(image_size // patch_size) ** 2`` tokens.
    """

    width: int = 1152
    depth: int = 27
    mlp_dim: int = 4304
    num_heads: int = 16
    patch_size: int = 14
    image_size: int = 224

    def __post_init__(self):
        _positive("SigLIPConfig", width=self.width, depth=self.depth, mlp_dim=self.mlp_dim,
                  num_heads=self.num_heads, patch_size=self.patch_size, image_size=self.image_size)
        if self.width % self.num_heads:
            raise ValueError(f"SigLIPConfig.width ({self.width}) must be a multiple of "
                             f"num_heads ({self.num_heads})")
        if self.image_size % self.patch_size:
            raise ValueError(f"SigLIPConfig.image_size ({self.image_size}) must be a multiple of "
                             f"patch_size ({self.patch_size})")

    @property
    def head_dim(self) -> int:
        return self.width // self.num_heads

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2


SO400M_14 = SigLIPConfig()


@dataclasses.dataclass(frozen=True)
class Pi0Config:
    """π0 / π0.5 model: PaliGemma (SigLIP + Gemma expert 0) and the action expert (expert 1).

    Attributes:
      pi05: False = π0 (state token, action/time MLP), True = π0.5 (time MLP -> adaRMSNorm).
      paligemma, action_expert: the two Gemma experts (same depth, heads, kv heads, head dim).
      siglip: image encoder dims, patch and image size.
      action_dim, action_horizon: AD, AH.
      max_token_len: T, the prompt length (tokens are padded to it).
      vocab_size: rows of the token embedding table.
      camera_names: the cameras the prefix embeds, in this order.
      dtype: compute dtype. "float32", or "bfloat16" activations with float32 norms, RoPE and
        softmax (openpi's default). Params may independently be float32 or bfloat16.
      discrete_state_input: π0.5 only: the state enters the prompt as discretized text
        (read by the tokenizer, not by the model).
      num_flow_steps: default Euler steps of the sampler.
    """

    pi05: bool
    paligemma: GemmaConfig
    action_expert: GemmaConfig
    siglip: SigLIPConfig = SO400M_14
    action_dim: int = 32
    action_horizon: int = 50
    max_token_len: int = 48
    vocab_size: int = PALIGEMMA_VOCAB_SIZE
    camera_names: tuple[str, ...] = OPENPI_CAMERAS
    dtype: ComputeDtype = "float32"
    discrete_state_input: bool = False
    num_flow_steps: int = 10

    def __post_init__(self):
        _positive("Pi0Config", action_dim=self.action_dim, action_horizon=self.action_horizon,
                  max_token_len=self.max_token_len, vocab_size=self.vocab_size,
                  num_flow_steps=self.num_flow_steps)
        a, b = self.paligemma, self.action_expert
        for field in ("depth", "num_heads", "num_kv_heads", "head_dim"):
            if getattr(a, field) != getattr(b, field):
                raise ValueError(f"Pi0Config: paligemma.{field} ({getattr(a, field)}) must equal "
                                 f"action_expert.{field} ({getattr(b, field)}): the experts share attention")
        if self.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"Pi0Config.dtype must be 'float32' or 'bfloat16', got {self.dtype!r}")
        if (not isinstance(self.camera_names, tuple) or not self.camera_names
                or not all(isinstance(c, str) for c in self.camera_names)
                or len(set(self.camera_names)) != len(self.camera_names)):
            raise ValueError(f"Pi0Config.camera_names must be a non-empty tuple of unique names, "
                             f"got {self.camera_names!r}")
        if b.width % 2:
            raise ValueError(f"Pi0Config: action_expert.width must be even (sincos time embedding), got {b.width}")

    @property
    def depth(self) -> int:
        return self.paligemma.depth

    @property
    def tokens_per_camera(self) -> int:
        return self.siglip.num_patches

    @property
    def prefix_len(self) -> int:
        """P = cameras x patches + max_token_len."""
        return len(self.camera_names) * self.tokens_per_camera + self.max_token_len

    @property
    def suffix_len(self) -> int:
        """S = AH (π0.5) or 1 + AH (π0: the state token first)."""
        return self.action_horizon + (0 if self.pi05 else 1)

    def replace(self, **changes) -> "Pi0Config":
        return dataclasses.replace(self, **changes)

    def without_cameras(self, cameras) -> "Pi0Config":
        """The config of a robot that never has ``cameras``: same params, shorter prefix.

        openpi feeds a camera a robot lacks as a zero image with mask False (LIBERO's right
        wrist). Such tokens are neither attended to nor advance the positions, and TempoFit never
        stores them as retrievable, so removing the camera from the prefix leaves every action and
        the memory's valid entries unchanged (``tests/test_models_inputs.py``) while the prefix
        loses ``tokens_per_camera`` tokens and one SigLIP pass per camera. Observations for the
        returned config must not carry the dropped cameras. TempoFit's default α_S is the prefix
        length: set ``TempoFitConfig.alpha_s`` to the old ``prefix_len`` to keep its FGTB scale.
        """
        cameras = (cameras,) if isinstance(cameras, str) else tuple(cameras)
        unknown = [c for c in cameras if c not in self.camera_names]
        if unknown or len(set(cameras)) != len(cameras):
            raise ValueError(f"without_cameras: cameras must be distinct names of {list(self.camera_names)}, "
                             f"got {list(cameras)}")
        keep = tuple(c for c in self.camera_names if c not in cameras)
        if not keep:
            raise ValueError(f"without_cameras: dropping {list(cameras)} leaves no camera")
        return dataclasses.replace(self, camera_names=keep)

    @classmethod
    def from_fixture(cls, config_json_path) -> "Pi0Config":
        """The config of an openpi fixture directory's ``config.json`` (see shared/fixtures/openpi)."""
        import json
        from pathlib import Path

        path = Path(config_json_path)
        if path.is_dir():
            path = path / "config.json"
        raw = json.loads(path.read_text())
        try:
            pc, sig = raw["pi0_config"], raw["siglip"]
            gemma = [GemmaConfig(**{k: int(raw[key][k]) for k in
                                    ("width", "depth", "mlp_dim", "num_heads", "num_kv_heads", "head_dim")})
                     for key in ("paligemma_gemma", "action_expert_gemma")]
            ph, pw = sig["patch_size"]
            ih, iw = raw["image_resolution"]
            if ph != pw or ih != iw:
                raise ValueError(f"{path}: only square patches/images are supported, got patch "
                                 f"{sig['patch_size']} image {raw['image_resolution']}")
            if sig.get("pool_type", "none") != "none" or sig.get("posemb", "learn") != "learn":
                raise ValueError(f"{path}: siglip pool_type must be 'none' and posemb 'learn', got "
                                 f"{sig.get('pool_type')!r} / {sig.get('posemb')!r}")
            siglip = SigLIPConfig(width=int(sig["width"]), depth=int(sig["depth"]), mlp_dim=int(sig["mlp_dim"]),
                                  num_heads=int(sig["num_heads"]), patch_size=int(ph), image_size=int(ih))
            if int(sig.get("head_out_features", gemma[0].width)) != gemma[0].width:
                raise ValueError(f"{path}: siglip head_out_features {sig['head_out_features']} != "
                                 f"paligemma width {gemma[0].width}")
            cfg = cls(pi05=bool(pc["pi05"]), paligemma=gemma[0], action_expert=gemma[1], siglip=siglip,
                      action_dim=int(pc["action_dim"]), action_horizon=int(pc["action_horizon"]),
                      max_token_len=int(pc["max_token_len"]), vocab_size=int(raw["vocab_size"]),
                      camera_names=tuple(raw["camera_names_in_order"]),
                      discrete_state_input=bool(pc.get("discrete_state_input", False)),
                      num_flow_steps=int(raw.get("num_flow_steps", 10)))
        except KeyError as e:
            raise ValueError(f"{path}: missing field {e} in the fixture config") from e
        for key, want in (("prefix_len", cfg.prefix_len), ("suffix_len", cfg.suffix_len),
                          ("image_tokens_per_camera", cfg.tokens_per_camera)):
            if key in raw and int(raw[key]) != want:
                raise ValueError(f"{path}: {key} is {raw[key]} but the dims give {want}")
        return cfg


_TINY_VLM = GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=16)
_TINY_EXPERT = GemmaConfig(width=16, depth=2, mlp_dim=32, num_heads=2, num_kv_heads=1, head_dim=16)
_TINY_SIGLIP = SigLIPConfig(width=16, depth=1, mlp_dim=32, num_heads=2, patch_size=8, image_size=32)

MODEL_CONFIGS: dict[str, Pi0Config] = {
    "pi0": Pi0Config(pi05=False, paligemma=GEMMA_2B, action_expert=GEMMA_300M,
                     action_horizon=50, max_token_len=48),
    "pi05": Pi0Config(pi05=True, paligemma=GEMMA_2B, action_expert=GEMMA_300M,
                      action_horizon=50, max_token_len=200, discrete_state_input=True),
    "pi05_libero": Pi0Config(pi05=True, paligemma=GEMMA_2B, action_expert=GEMMA_300M,
                             action_horizon=10, max_token_len=200, discrete_state_input=False),
    # Small test / simulation configs: asymmetric experts (like gemma_2b vs gemma_300m), 32x32
    # images with patch 8 -> 16 tokens per camera, a 128-entry vocabulary.
    "pi0_tiny": Pi0Config(pi05=False, paligemma=_TINY_VLM, action_expert=_TINY_EXPERT, siglip=_TINY_SIGLIP,
                          action_dim=4, action_horizon=4, max_token_len=8, vocab_size=128),
    "pi05_tiny": Pi0Config(pi05=True, paligemma=_TINY_VLM, action_expert=_TINY_EXPERT, siglip=_TINY_SIGLIP,
                           action_dim=4, action_horizon=4, max_token_len=8, vocab_size=128,
                           discrete_state_input=True),
}


def get_model_config(name: str, **overrides) -> Pi0Config:
    """A registered model config by name, with optional field overrides (e.g. ``dtype="bfloat16"``)."""
    if name not in MODEL_CONFIGS:
        raise KeyError(f"unknown model config {name!r}; known: {sorted(MODEL_CONFIGS)}")
    cfg = MODEL_CONFIGS[name]
    return dataclasses.replace(cfg, **overrides) if overrides else cfg
