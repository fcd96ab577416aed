"""openpi parity: run our model on a fixture's inputs and compare every reference output.

A fixture directory (format: shared/fixtures/openpi/README.md) holds ``config.json``,
``params/`` (openpi orbax), ``reference.npz`` (float32 model) and optionally
``reference_bf16.npz`` (bfloat16 compute). Everything (dims, vocab, horizon, token length,
batch, cameras) is derived from ``config.json`` and the array shapes.

Metric per output: max |ours - ref| and the relative error ‖ours - ref‖₂ / ‖ref‖₂; bool and
integer outputs must match exactly; NaN anywhere fails.

Tolerances:
  * float32: relative error ≤ 1e-5 (openpi's own jit-vs-stepwise differences are ≤ 1e-6 abs).
  * bfloat16 against ``reference_bf16.npz``: relative error ≤ 0.06 for every output. Why:
    bf16 keeps 8 significant bits (unit roundoff 2^-8 ≈ 3.9e-3); after a few layers two bf16
    implementations whose roundings fall at different places differ from the exact result by
    about as much as openpi bf16 differs from openpi float32. The README reports those
    differences as 1e-2..4e-2 absolute on v_t / sample_actions / loss, which on the shipped
    fixtures is a relative error of at most ≈ 0.03 (``bf16_reference_spread`` computes it);
    our bf16 and openpi's bf16 may each be that far from float32 in independent directions, so
    their mutual difference is bounded by about twice that: 0.06.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from tempofit_jax.config import Pi0Config
from tempofit_jax.models import pi0

F32_RTOL = 1e-5
BF16_RTOL = 0.03

# Arrays of reference.npz that are inputs, not outputs.
INPUT_KEYS = ("state", "tokenized_prompt", "tokenized_prompt_mask", "sample_noise", "velocity_x_t",
              "velocity_time", "loss_actions", "loss_rng_key_data", "discretized_state")


@dataclasses.dataclass(frozen=True)
class Row:
    """One compared output."""

    name: str
    max_abs: float
    rel: float
    tol: float
    exact: bool
    ok: bool
    note: str = ""


def load_params(fixture_dir: str | Path) -> dict:
    """The fixture's ``params/`` orbax checkpoint as our nested param dict (numpy leaves)."""
    from tempofit_jax.convert.openpi import load_openpi_params

    return load_openpi_params(Path(fixture_dir) / "params")


def load_reference(fixture_dir: str | Path, dtype: str = "float32") -> dict[str, np.ndarray]:
    name = {"float32": "reference.npz", "bfloat16": "reference_bf16.npz"}[dtype]
    path = Path(fixture_dir) / name
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found (needed for --dtype {dtype})")
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def observation_from_reference(config: Pi0Config, ref: Mapping[str, np.ndarray]) -> pi0.Observation:
    """The ``Observation`` of a fixture's inputs (``image/<cam>``, ``image_mask/<cam>``, ...)."""
    missing = [k for k in [f"image/{c}" for c in config.camera_names] + [f"image_mask/{c}" for c in config.camera_names]
               + ["state", "tokenized_prompt", "tokenized_prompt_mask"] if k not in ref]
    if missing:
        raise KeyError(f"reference inputs missing: {missing}")
    return pi0.Observation(
        images={c: jnp.asarray(ref[f"image/{c}"]) for c in config.camera_names},
        image_masks={c: jnp.asarray(ref[f"image_mask/{c}"]) for c in config.camera_names},
        state=jnp.asarray(ref["state"]),
        tokenized_prompt=jnp.asarray(ref["tokenized_prompt"]),
        tokenized_prompt_mask=jnp.asarray(ref["tokenized_prompt_mask"]),
    )


@functools.partial(jax.jit, static_argnames=("shape",))
def draw_loss_noise_time(loss_key_data, shape: tuple[int, ...]):
    """Our draws of the loss noise / time from the fixture's raw key (cached per shape)."""
    return pi0.draw_loss_noise_time(jax.random.wrap_key_data(loss_key_data), shape)


def model_outputs(params, config: Pi0Config, obs: pi0.Observation, x_t, time, noise, loss_actions,
                  ref_loss_noise, ref_loss_time, our_loss_noise, our_loss_time, num_steps: int = 10) -> dict:
    """All outputs of the fixture format under the reference's key names (one compile).

    The loss rows (``loss``, ``loss_x_t``, ``loss_u_t``, ``loss_v_t``) are evaluated at the
    reference's drawn noise/time, so they test the model; ``loss_noise`` / ``loss_time`` are our
    draws from the key (RNG parity); ``loss_from_key`` is the loss at our own draws (end to end).
    The loss is assembled from the same pieces as ``pi0.loss_terms_from_draws``
    (``flow_matching_targets``, ``forward_uncached``, mean over AD of (v_t - u_t)²).
    """
    po = pi0.prefix_forward(params, config, obs)
    so = pi0.suffix_forward(params, config, po.cache, x_t, time)
    actions, traj = pi0.sample_from_cache(params, config, po.cache, noise, num_steps=num_steps,
                                          return_trajectory=True)
    # One uncached pass over a batch of 3B (examples are independent): the velocity inputs, the
    # loss at the reference's draws, the loss at our own draws.
    b = loss_actions.shape[0]
    la = loss_actions.astype(jnp.float32)
    x_ref, u_ref = pi0.flow_matching_targets(la, ref_loss_noise, ref_loss_time)
    x_own, u_own = pi0.flow_matching_targets(la, our_loss_noise, our_loss_time)
    obs3 = jax.tree.map(lambda a: jnp.concatenate([a, a, a], axis=0), obs)
    unc = pi0.forward_uncached(params, config, obs3, jnp.concatenate([x_t, x_ref, x_own]),
                               jnp.concatenate([time, ref_loss_time, our_loss_time]))
    v_vel, v_ref, v_own = unc["v_t"][:b], unc["v_t"][b:2 * b], unc["v_t"][2 * b:]
    lt = {"loss": jnp.mean(jnp.square(v_ref - u_ref), axis=-1), "x_t": x_ref, "u_t": u_ref, "v_t": v_ref}
    loss_own = jnp.mean(jnp.square(v_own - u_own), axis=-1)
    out = {
        "prefix_tokens": po.tokens, "prefix_mask": po.mask, "prefix_ar_mask": po.ar_mask,
        "prefix_attn_mask": po.attn_mask, "prefix_positions": po.positions,
        "prefix_out": po.out, "kv_cache_k": po.cache.k, "kv_cache_v": po.cache.v,
        "velocity_suffix_tokens": so.tokens, "velocity_suffix_mask": so.mask,
        "velocity_suffix_ar_mask": so.ar_mask, "velocity_suffix_attn_mask": so.attn_mask,
        "velocity_full_attn_mask": so.full_attn_mask, "velocity_suffix_positions": so.positions,
        "velocity_suffix_out": so.out, "velocity_v_t": so.v_t,
        "velocity_v_t_full_forward": v_vel, "full_attn_mask_uncached": unc["attn_mask"][:b],
        "full_positions_uncached": unc["positions"][:b],
        "sample_trajectory_x": traj.x, "sample_trajectory_v": traj.v, "sample_times": traj.times,
        "sample_actions": actions,
        "loss": lt["loss"], "loss_x_t": lt["x_t"], "loss_u_t": lt["u_t"], "loss_v_t": lt["v_t"],
        "loss_noise": our_loss_noise, "loss_time": our_loss_time, "loss_from_key": loss_own,
    }
    if so.adarms_cond is not None:
        out["velocity_adarms_cond"] = so.adarms_cond
    return out


@functools.lru_cache(maxsize=None)
def _jitted_model_outputs(compiler_options: tuple[tuple[str, Any], ...]):
    return jax.jit(model_outputs, static_argnames=("config", "num_steps"),
                   compiler_options=dict(compiler_options) or None)


def run_fixture_model(fixture_dir: str | Path, dtype: str = "float32", params: dict | None = None,
                      compiler_options: Mapping[str, Any] | None = None):
    """(config, our outputs as numpy, float32 reference) for a fixture directory.

    ``compiler_options``: XLA options for the one compile (tests pass
    ``{"xla_backend_optimization_level": 0}`` to halve CPU compile time)."""
    fixture_dir = Path(fixture_dir)
    config = Pi0Config.from_fixture(fixture_dir / "config.json").replace(dtype=dtype)
    ref = load_reference(fixture_dir, "float32")
    params = load_params(fixture_dir) if params is None else params
    obs = observation_from_reference(config, ref)
    pi0.validate_observation(config, obs)
    steps = int(ref["sample_trajectory_v"].shape[0]) if "sample_trajectory_v" in ref else config.num_flow_steps
    key = jnp.asarray(ref["loss_rng_key_data"])
    our_noise, our_time = draw_loss_noise_time(key, tuple(ref["loss_actions"].shape))
    a = {k: jnp.asarray(ref[k]) for k in ("velocity_x_t", "velocity_time", "sample_noise", "loss_actions",
                                          "loss_noise", "loss_time")}
    fn = _jitted_model_outputs(tuple(sorted((compiler_options or {}).items())))
    ours = fn(params, config, obs, a["velocity_x_t"], a["velocity_time"], a["sample_noise"],
                         a["loss_actions"], a["loss_noise"], a["loss_time"], our_noise, our_time, num_steps=steps)
    return config, {k: np.asarray(jax.device_get(v)) for k, v in ours.items()}, ref


def compare_arrays(name: str, ours: np.ndarray | None, ref: np.ndarray, rtol: float) -> Row:
    """Row for one output: exact for bool/int, relative L2 error ≤ rtol (and no NaN) for floats."""
    if ours is None:
        return Row(name, float("nan"), float("nan"), rtol, False, False, "not produced by our model")
    if ours.shape != ref.shape:
        return Row(name, float("nan"), float("nan"), rtol, False, False,
                   f"shape {ours.shape} != reference {ref.shape}")
    exact = ref.dtype == np.bool_ or np.issubdtype(ref.dtype, np.integer)
    if exact:
        diff = np.abs(ours.astype(np.int64) - ref.astype(np.int64))
        n_bad = int(np.count_nonzero(diff))
        return Row(name, float(diff.max(initial=0)), float(n_bad), 0.0, True, n_bad == 0,
                   "" if n_bad == 0 else f"{n_bad} entries differ")
    o, r = ours.astype(np.float64), ref.astype(np.float64)
    if np.isnan(o).any() or np.isnan(r).any():
        return Row(name, float("nan"), float("nan"), rtol, False, False, "NaN")
    d = o - r
    max_abs = float(np.abs(d).max(initial=0.0))
    ref_norm = float(np.linalg.norm(r))
    rel = float(np.linalg.norm(d)) / ref_norm if ref_norm > 0 else float(np.linalg.norm(d))
    return Row(name, max_abs, rel, rtol, False, rel <= rtol)


def output_keys(ref: Mapping[str, np.ndarray]) -> list[str]:
    return [k for k in ref if k not in INPUT_KEYS and not k.startswith(("image/", "image_mask/"))]


def check_fixture(fixture_dir: str | Path, dtype: str = "float32", *, rtol: float | None = None,
                  params: dict | None = None, compiler_options: Mapping[str, Any] | None = None) -> list[Row]:
    """Compare every output of the fixture's reference (float32: reference.npz; bfloat16:
    reference_bf16.npz) with our model run at ``dtype``. Returns one Row per output, plus
    ``loss_from_key`` (our loss at our own draws from ``loss_rng_key_data`` vs the reference loss)."""
    if dtype not in ("float32", "bfloat16"):
        raise ValueError(f"dtype must be 'float32' or 'bfloat16', got {dtype!r}")
    _, ours, ref32 = run_fixture_model(fixture_dir, dtype, params, compiler_options)
    ref = ref32 if dtype == "float32" else load_reference(fixture_dir, "bfloat16")
    tol = rtol if rtol is not None else (F32_RTOL if dtype == "float32" else BF16_RTOL)
    rows = [compare_arrays(k, ours.get(k), ref[k], tol) for k in output_keys(ref)]
    if "loss" in ref:
        rows.append(compare_arrays("loss_from_key", ours["loss_from_key"], ref["loss"], tol))
    return rows


def bf16_reference_spread(fixture_dir: str | Path) -> dict[str, float]:
    """Relative error of openpi bf16 (reference_bf16.npz) against openpi float32 (reference.npz)."""
    r32, r16 = load_reference(fixture_dir, "float32"), load_reference(fixture_dir, "bfloat16")
    return {k: compare_arrays(k, r16[k].astype(np.float32), r32[k], 1.0).rel for k in output_keys(r16)}


def format_table(rows: list[Row]) -> str:
    """A fixed-width table: output, max abs diff, relative error, tolerance, ok."""
    lines = [f"{'output':32s} {'max abs diff':>13s} {'rel error':>11s} {'tolerance':>10s}  ok"]
    for r in rows:
        rel = "exact" if r.exact and r.ok else (f"{int(r.rel)} bad" if r.exact else f"{r.rel:.3e}")
        tol = "exact" if r.exact else f"{r.tol:.1e}"
        lines.append(f"{r.name:32s} {r.max_abs:13.3e} {rel:>11s} {tol:>10s}  {'ok' if r.ok else 'FAIL'}"
                     + (f"  ({r.note})" if r.note else ""))
    n_bad = sum(not r.ok for r in rows)
    lines.append(f"{len(rows) - n_bad}/{len(rows)} outputs within tolerance")
    return "\n".join(lines)


def fixture_summary(fixture_dir: str | Path) -> str:
    raw = json.loads((Path(fixture_dir) / "config.json").read_text())
    return f"{Path(fixture_dir).name}: {raw.get('model_type', '?')} (prefix {raw.get('prefix_len')}, suffix {raw.get('suffix_len')})"
