"""Train machinery on a problem with a known answer: schedule, clipped AdamW, EMA, resume, export."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tempofit_jax.train.checkpoint import (checkpoint_manager, dir_size_bytes, export_params, load_params,
                                           restore_latest, save_state)
from tempofit_jax.train.optim import OptimConfig, lr_schedule, make_optimizer
from tempofit_jax.train.state import init_train_state
from tempofit_jax.train.step import make_train_step

OPT = OptimConfig(peak_lr=0.05, warmup_steps=2, decay_steps=10, end_lr=0.005, weight_decay=0.1,
                  b1=0.9, b2=0.95, eps=1e-8, clip_norm=0.5)
EMA = 0.9


def _problem():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(16, 3)).astype(np.float32)
    y = rng.normal(size=(16, 2)).astype(np.float32)
    params = {"w": rng.normal(size=(3, 2)).astype(np.float32), "b": np.zeros(2, np.float32)}
    return x, y, params


def _loss(params, rng, batch):
    # rng-dependent noise on the target makes the step's key matter (checked by resume)
    noise = 0.01 * jax.random.normal(rng, batch["y"].shape)
    pred = batch["x"] @ params["w"] + params["b"]
    return jnp.mean((pred - batch["y"] - noise) ** 2)


@pytest.fixture(scope="module")
def step_fn():
    tx = make_optimizer(OPT)
    return tx, make_train_step(_loss, tx, EMA, lr_schedule(OPT))


def _np_reference(params, x, y, keys, n_steps):
    """float64 re-derivation: grads by hand, global-norm clip, AdamW (decay on matrices), EMA."""
    p = {k: v.astype(np.float64) for k, v in params.items()}
    ema = {k: v.copy() for k, v in p.items()}
    m = {k: np.zeros_like(v) for k, v in p.items()}
    v2 = {k: np.zeros_like(v) for k, v in p.items()}
    sched = lr_schedule(OPT)
    for t in range(n_steps):
        noise = np.asarray(0.01 * jax.random.normal(jax.random.fold_in(keys, t), y.shape), np.float64)
        r = x @ p["w"] + p["b"] - y - noise
        g = {"w": 2 * x.T.astype(np.float64) @ r / r.size, "b": 2 * r.sum(0) / r.size}
        gn = np.sqrt(sum((gi ** 2).sum() for gi in g.values()))
        scale = min(1.0, OPT.clip_norm / gn)
        lr = float(sched(t))
        for k in p:
            gk = g[k] * scale
            m[k] = OPT.b1 * m[k] + (1 - OPT.b1) * gk
            v2[k] = OPT.b2 * v2[k] + (1 - OPT.b2) * gk ** 2
            mh = m[k] / (1 - OPT.b1 ** (t + 1))
            vh = v2[k] / (1 - OPT.b2 ** (t + 1))
            upd = mh / (np.sqrt(vh) + OPT.eps) + (OPT.weight_decay * p[k] if p[k].ndim >= 2 else 0.0)
            p[k] = p[k] - lr * upd
            ema[k] = EMA * ema[k] + (1 - EMA) * p[k]
    return p, ema


def test_schedule_shape():
    s = lr_schedule(OPT)
    assert float(s(0)) == 0.0
    assert float(s(OPT.warmup_steps)) == pytest.approx(OPT.peak_lr)
    assert float(s(OPT.decay_steps)) == pytest.approx(OPT.end_lr)
    vals = [float(s(t)) for t in range(OPT.warmup_steps, OPT.decay_steps + 1)]
    assert all(a >= b for a, b in zip(vals, vals[1:]))


def test_step_matches_float64_reference(step_fn):
    tx, step = step_fn
    x, y, params = _problem()
    key = jax.random.key(3)
    state = init_train_state(params, tx)
    batch = {"x": jnp.asarray(x), "y": jnp.asarray(y)}
    losses = []
    for _ in range(6):
        state, met = step(state, batch, key)
        losses.append(float(met["loss"]))
    ref_p, ref_ema = _np_reference(params, x, y, key, 6)
    for k in params:
        np.testing.assert_allclose(np.asarray(state.params[k]), ref_p[k], rtol=2e-5, atol=2e-6)
        np.testing.assert_allclose(np.asarray(state.ema_params[k]), ref_ema[k], rtol=2e-5, atol=2e-6)
    assert int(state.step) == 6
    assert losses[-1] < losses[0]


def test_resume_is_bit_identical(step_fn, tmp_path):
    tx, step = step_fn
    x, y, params = _problem()
    key = jax.random.key(5)
    batch = {"x": jnp.asarray(x), "y": jnp.asarray(y)}
    straight = init_train_state(params, tx)
    for _ in range(6):
        straight, _ = step(straight, batch, key)

    mngr = checkpoint_manager(tmp_path / "run")
    assert restore_latest(mngr, init_train_state(params, tx)) is None
    s = init_train_state(params, tx)
    for _ in range(3):
        s, _ = step(s, batch, key)
    assert save_state(mngr, s) == 3
    mngr.close()
    mngr = checkpoint_manager(tmp_path / "run")
    resumed = restore_latest(mngr, init_train_state(params, tx))
    assert int(resumed.step) == 3
    for _ in range(3):
        resumed, _ = step(resumed, batch, key)
    for a, b in zip(jax.tree.leaves(straight), jax.tree.leaves(resumed)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_restore_refuses_other_tree(step_fn, tmp_path):
    tx, step = step_fn
    _, _, params = _problem()
    mngr = checkpoint_manager(tmp_path / "run")
    save_state(mngr, init_train_state(params, tx))
    other = {"w": np.zeros((4, 2), np.float32), "b": np.zeros(2, np.float32)}
    with pytest.raises(Exception):
        restore_latest(mngr, init_train_state(other, tx))


def test_export_bfloat16_round_trip(tmp_path):
    _, _, params = _problem()
    big = {"w": np.random.default_rng(1).normal(size=(256, 512)).astype(np.float32), "b": params["b"]}
    path = export_params(big, tmp_path / "params")
    back = load_params(path, dtype=None)
    assert back["w"].dtype == jnp.bfloat16
    np.testing.assert_array_equal(np.asarray(back["w"]), np.asarray(jnp.asarray(big["w"], jnp.bfloat16)))
    # 2 bytes a value (+ small metadata): the size budget of the shipped checkpoint holds per value
    assert dir_size_bytes(path) < 2 * big["w"].size + 64_000


def test_ema_warmup_matches_reference():
    """EMA with the num-updates warm-up: decay_t = min(decay, (1 + t) / (10 + t)); a float64
    re-run of the same parameter trajectory gives the same average."""
    from tempofit_jax.train.step import ema_decay_at

    tx = make_optimizer(OPT)
    step = make_train_step(_loss, tx, 0.999, lr_schedule(OPT), ema_warmup=True)
    x, y, params = _problem()
    key = jax.random.key(7)
    state = init_train_state(params, tx)
    batch = {"x": jnp.asarray(x), "y": jnp.asarray(y)}
    ema = {k: v.astype(np.float64) for k, v in params.items()}
    for t in range(5):
        state, _ = step(state, batch, key)
        d = min(0.999, (1 + t) / (10 + t))
        assert float(ema_decay_at(t, 0.999, True)) == pytest.approx(d)
        ema = {k: d * ema[k] + (1 - d) * np.asarray(state.params[k], np.float64) for k in ema}
    for k in params:
        np.testing.assert_allclose(np.asarray(state.ema_params[k]), ema[k], rtol=2e-5, atol=2e-6)
    # early on the warm-up EMA follows the params far more closely than a plain 0.999 one
    assert float(ema_decay_at(0, 0.999, True)) == pytest.approx(0.1)
    assert float(ema_decay_at(10**6, 0.999, True)) == pytest.approx(0.999)
    assert float(ema_decay_at(0, 0.999, False)) == pytest.approx(0.999)
