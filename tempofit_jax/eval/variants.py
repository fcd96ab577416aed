"""The paper's ablation rows (Table IV) as named ``TempoFitConfig`` s for a decoder of ``depth``."""

from __future__ import annotations

import dataclasses

from tempofit_jax.config import MEMORYLESS, TempoFitConfig, default_memory_layers

BETAS = (0.0, 0.05, 0.1, 0.25, 0.5, 1.0)
FRAME_STACKS = (2, 4)
WRITE_STRIDES = (2, 4)


@dataclasses.dataclass(frozen=True)
class FrameStacking:
    """The frame-stacking baseline as an evaluation variant: the frozen policy sees its last
    ``k`` frames (``make_policy(frame_stack=k)``, TempoFit off). ``enabled`` is False (it keeps
    no TempoFit memory), but it is not the memoryless policy: the harness gives it its own
    compiled rollout."""

    k: int
    enabled: bool = dataclasses.field(default=False, init=False)

    def __post_init__(self):
        if self.k < 2:
            raise ValueError(f"FrameStacking.k must be >= 2 (k = 1 is the memoryless policy), got {self.k}")


def is_memoryless(cfg) -> bool:
    """The plain memoryless policy (not frame stacking)."""
    return isinstance(cfg, TempoFitConfig) and not cfg.enabled
CAPACITIES = (4, 8, 16, 32)


def paper_variants(depth: int, base: TempoFitConfig | None = None, *, betas=BETAS,
                   capacities=CAPACITIES) -> dict[str, TempoFitConfig]:
    """name -> config, in the paper's row order. ``base`` is "TempoFit full" (default settings).

    Rows: memoryless; tempofit (full); no_fgtb (KV memory only); qk (Q-to-K retrieval);
    concat (injection by concatenation); residual_no_norm; layers_all / layers_lower
    (first half) / layers_upper (second half) / layers_default; C4..C32; beta_<β>.
    """
    base = TempoFitConfig() if base is None else base
    if not base.enabled:
        raise ValueError("paper_variants: base must be an enabled TempoFitConfig")
    half = depth // 2
    rep = dataclasses.replace
    out = {
        "memoryless": MEMORYLESS,
        "tempofit": base,
        "no_fgtb": rep(base, fgtb=False),
        "qk": rep(base, retrieval="qk"),
        "concat": rep(base, injection="concat"),
        "residual_no_norm": rep(base, injection="residual"),
        "layers_all": rep(base, layers=tuple(range(depth))),
        "layers_lower": rep(base, layers=tuple(range(half))),
        "layers_upper": rep(base, layers=tuple(range(half, depth))),
        "layers_default": rep(base, layers=default_memory_layers(depth)),
    }
    for c in capacities:
        out[f"C{c}"] = rep(base, capacity=c)
    for b in betas:
        out[f"beta_{b:g}"] = rep(base, beta=b)
    return out


def all_variants(depth: int, base: TempoFitConfig | None = None, *, frame_stacks=FRAME_STACKS,
                 write_strides=WRITE_STRIDES) -> dict:
    """:func:`paper_variants`, the frame-stacking baselines ``framestack_<k>`` and, beyond the
    paper, ``write_every_<k>``: TempoFit full storing every k-th frame (C slots span C·k calls),
    ``placebo``: TempoFit full with ``gain=0`` (memory kept, retrieved and written, nothing
    injected), the null row: it must act as memoryless, bit for bit, and ``keys_only`` /
    ``values_only``: TempoFit full loading its history into the current keys / values alone
    (``load``: where the tokens attend against what they carry)."""
    base = TempoFitConfig() if base is None else base
    strides = {f"write_every_{k}": dataclasses.replace(base, write_every=k) for k in write_strides}
    return {**paper_variants(depth, base), **{f"framestack_{k}": FrameStacking(k) for k in frame_stacks},
            **strides, "placebo": dataclasses.replace(base, gain=0.0),
            "keys_only": dataclasses.replace(base, load="k"), "values_only": dataclasses.replace(base, load="v")}


def select(variants: dict[str, TempoFitConfig], names) -> dict[str, TempoFitConfig]:
    """The named subset, in the given order; an unknown name is an error listing the known ones."""
    names = list(names)
    bad = [n for n in names if n not in variants]
    if bad:
        raise ValueError(f"unknown variant(s) {bad}; known: {list(variants)}")
    return {n: variants[n] for n in names}


def describe(cfg, depth: int) -> str:
    """One line for tables: 'memoryless', 'frame stacking', or the switches of the variant."""
    if isinstance(cfg, FrameStacking):
        return f"frame stacking, last {cfg.k} frames (no TempoFit)"
    if not cfg.enabled:
        return "memoryless"
    layers = cfg.resolved_layers(depth)
    contiguous = len(layers) > 1 and layers == tuple(range(layers[0], layers[-1] + 1))
    lay = f"{layers[0]}-{layers[-1]}" if contiguous else ",".join(map(str, layers))
    return (f"L={lay} C={cfg.capacity} β={cfg.beta:g} {cfg.retrieval} "
            f"{cfg.injection}{'' if cfg.fgtb else ' no-FGTB'}"
            f"{'' if cfg.write_every == 1 else f' write every {cfg.write_every}'}"
            f"{'' if cfg.write_on == 'call' else ' write on act'}"
            f"{'' if not cfg.write_novelty else f' write if novel ≥ {cfg.write_novelty:g}'}"
            f"{'' if cfg.gain == 1 else f' gain {cfg.gain:g}' + (' (placebo)' if cfg.gain == 0 else '')}"
            f"{'' if cfg.load == 'kv' else f' into {cfg.load.upper()} only'}")


_SPEC_KINDS = {"enabled": "bool", "layers": "layers", "capacity": "int", "beta": "float", "alpha_s": "float|none",
               "retrieval": "str", "fgtb": "bool", "injection": "str", "epsilon": "float", "store": "str",
               "retrieval_impl": "str", "write_every": "int", "write_on": "str",
               "write_novelty": "float", "gain": "float", "load": "str"}


def _spec_value(spec: str, key: str, raw: str):
    kind = _SPEC_KINDS[key]
    want = {"bool": "true or false", "layers": "layer indices like 3-5 or 0+4+8", "int": "an integer",
            "float": "a number", "float|none": "a number or none", "str": "a word"}[kind]
    try:
        if kind == "bool":
            if raw.lower() not in ("true", "false"):
                raise ValueError
            return raw.lower() == "true"
        if kind == "layers":
            if "-" in raw:
                lo, hi = raw.split("-")
                return tuple(range(int(lo), int(hi) + 1))
            return tuple(int(x) for x in raw.split("+"))
        if kind == "int":
            return int(raw)
        if kind == "float|none":
            return None if raw.lower() == "none" else float(raw)
        if kind == "float":
            return float(raw)
        if not raw.isidentifier():
            raise ValueError
        return raw
    except ValueError:
        raise ValueError(f"variant spec {spec!r}: {key} expects {want}, got {raw!r}") from None


def parse_variant_spec(spec: str, base: TempoFitConfig | None = None) -> tuple[str, TempoFitConfig]:
    """``"NAME:field=value,field=value"`` -> (NAME, ``base`` with those ``TempoFitConfig`` fields
    replaced); ``base`` defaults to TempoFit full. E.g. ``span64:capacity=32,write_every=2`` or
    ``mid:layers=4-7,beta=0.5``. Layers are ``a-b`` (inclusive) or ``a+b+c``. Every part is
    checked: an unknown field, a repeated one or a malformed value is an error naming it."""
    base = TempoFitConfig() if base is None else base
    name, sep, body = spec.partition(":")
    if not sep or not name.strip() or not body.strip():
        raise ValueError(f"variant spec {spec!r}: expected NAME:field=value[,field=value...]")
    name = name.strip()
    if not all(ch.isalnum() or ch in "_.-" for ch in name):
        raise ValueError(f"variant spec {spec!r}: the name may hold letters, digits, '_', '.', '-'; got {name!r}")
    changes = {}
    for part in body.split(","):
        key, eq, raw = part.partition("=")
        key, raw = key.strip(), raw.strip()
        if not eq or not raw:
            raise ValueError(f"variant spec {spec!r}: expected field=value, got {part!r}")
        if key not in _SPEC_KINDS:
            raise ValueError(f"variant spec {spec!r}: unknown field {key!r}; TempoFitConfig fields: {list(_SPEC_KINDS)}")
        if key in changes:
            raise ValueError(f"variant spec {spec!r}: field {key!r} given twice")
        changes[key] = _spec_value(spec, key, raw)
    try:
        return name, dataclasses.replace(base, **changes)
    except ValueError as e:
        raise ValueError(f"variant spec {spec!r}: {e}") from None


def resolve_rows(names, custom, depth: int, *, bundle=None, where: str = "variants",
                 custom_where: str = "custom") -> dict:
    """name -> config of a run's rows, in order: ``names`` (the names of :func:`all_variants`,
    ``("all",)`` for every one of them, ``bundle`` for the bundle's measured memory,
    ``eval.bundle_memory``), then the ``custom`` specs (:func:`parse_variant_spec`). Unknown
    names, a custom name that is already a row, layers outside the decoder and a ``bundle``
    without ``memory.json`` are errors naming ``where`` / ``custom_where``."""
    table = all_variants(depth)
    names = list(table) if tuple(names) == ("all",) else list(names)
    if "bundle" in names:
        if bundle is None:
            raise ValueError(f"{where}: 'bundle' names a policy bundle's measured memory, and no bundle was given")
        table = {**table, "bundle": bundle.require_memory(f"{where} 'bundle'")}
    rows = select(table, names)
    for spec in custom:
        name, c = parse_variant_spec(spec)
        if name in rows:
            raise ValueError(f"{custom_where}: the name {name!r} of {spec!r} is already a row of this run")
        c.resolved_layers(depth)  # layers outside the decoder are refused before anything compiles
        rows[name] = c
    return rows
