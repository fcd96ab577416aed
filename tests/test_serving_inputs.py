"""Serving layers without a socket: wire codec (against openpi_client's own), observation
mapping and its errors, norm stats (float64 re-derivation of openpi's formulas), episode
boundaries, batch-axis discovery and the row-masked select."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from openpi_client import msgpack_numpy

from tempofit_jax.serving import codec, normalize
from tempofit_jax.serving.engine import SHARED, default_buckets, find_batch_axes, gather_rows, scatter_rows
from tempofit_jax.serving.inputs import Control, InputError, parse_observation
from tempofit_jax.serving.outputs import map_actions
from tempofit_jax.serving.sessions import CapacityError, SessionTable, starts_episode
from tempofit_jax.serving.spec import ALOHA, LIBERO, ModelIO, check_compatible

MODEL = ModelIO(("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"), (6, 5), 16, 4, 10)


def encode(prompt, state):
    ids = [1] + [b + 3 for b in prompt.encode()]
    if len(ids) > 10:
        raise ValueError(f"prompt is {len(ids)} tokens, more than max_token_len 10")
    tok = np.zeros(10, np.int32)
    tok[: len(ids)] = ids
    return tok, np.arange(10) < len(ids)


# -- codec ---------------------------------------------------------------------------------------
DTYPES = [np.uint8, np.int16, np.int32, np.int64, np.float16, np.float32, np.float64, np.bool_]


@settings(max_examples=40, deadline=None)
@given(
    st.sampled_from(DTYPES),
    st.lists(st.integers(0, 4), min_size=0, max_size=3),
    st.integers(0, 2**31 - 1),
)
def test_codec_matches_openpi_client_both_ways(dtype, shape, seed):
    x = (np.random.default_rng(seed).uniform(-100, 100, shape)).astype(dtype)
    msg = {"a": x, "nested": {"s": "text", "n": 3, "g": np.float32(1.5)}, "l": [1, 2.0]}
    ours = codec.unpack(msgpack_numpy.packb(msg))
    theirs = msgpack_numpy.unpackb(codec.pack(msg))
    for got in (ours, theirs):
        assert got["a"].dtype == x.dtype and got["a"].shape == x.shape
        np.testing.assert_array_equal(got["a"], x)
        assert got["nested"]["s"] == "text" and got["nested"]["n"] == 3 and got["l"] == [1, 2.0]
        assert got["nested"]["g"] == np.float32(1.5) and got["nested"]["g"].dtype == np.float32


def test_codec_rejects_bad_records():
    good = msgpack_numpy.packb({"x": np.zeros((2, 3), np.float32)})
    with pytest.raises(codec.WireError, match="not valid msgpack"):
        codec.unpack(good[:-5])
    short = {b"__ndarray__": True, b"data": b"\0" * 10, b"dtype": "<f4", b"shape": [2, 3]}
    with pytest.raises(codec.WireError, match="needs 24 bytes, got 10"):
        codec.unpack(codec.msgpack.packb(short))
    obj = {b"__ndarray__": True, b"data": b"", b"dtype": "|O", b"shape": [0]}
    with pytest.raises(codec.WireError, match="not accepted"):
        codec.unpack(codec.msgpack.packb(obj))
    with pytest.raises(codec.WireError, match="expected a binary frame"):
        codec.unpack("text")


# -- inputs ------------------------------------------------------------------------------------
def libero_obs(rng, **kw):
    o = {
        "observation/image": rng.integers(0, 256, (6, 5, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (6, 5, 3), dtype=np.uint8),
        "observation/state": rng.uniform(-1, 1, 8).astype(np.float32),
        "prompt": "open",
    }
    o.update(kw)
    return o


def test_libero_mapping_values():
    rng = np.random.default_rng(0)
    o = libero_obs(rng)
    row, ctl = parse_observation(o, LIBERO, MODEL, encode)
    np.testing.assert_allclose(row.images["base_0_rgb"], o["observation/image"] / 255.0 * 2 - 1, atol=1e-6)
    np.testing.assert_allclose(row.images["left_wrist_0_rgb"], o["observation/wrist_image"] / 255.0 * 2 - 1, atol=1e-6)
    assert row.image_masks == {"base_0_rgb": True, "left_wrist_0_rgb": True, "right_wrist_0_rgb": False}
    assert not row.images["right_wrist_0_rgb"].any()
    assert row.state.shape == (16,) and row.state.dtype == np.float32
    np.testing.assert_array_equal(row.state[:8], o["observation/state"])
    assert not row.state[8:].any()
    assert row.tokens[: 5].tolist() == [1] + [b + 3 for b in b"open"] and row.token_mask.sum() == 5
    assert ctl == Control(None, False)
    # float images in [0, 1] are openpi's other convention; CHW is accepted (ALOHA sends CHW)
    f = rng.uniform(0, 1, (6, 5, 3))
    row2, _ = parse_observation(libero_obs(rng, **{"observation/image": f}), LIBERO, MODEL, encode)
    np.testing.assert_allclose(row2.images["base_0_rgb"], f * 2 - 1, atol=1e-6)
    chw = o["observation/image"].transpose(2, 0, 1).copy()
    row3, _ = parse_observation({**o, "observation/image": chw}, LIBERO, MODEL, encode)
    np.testing.assert_array_equal(row3.images["base_0_rgb"], row.images["base_0_rgb"])


def test_aloha_mapping_nested_keys():
    model = ModelIO(MODEL.cameras, (6, 5), 16, 4, 10)
    rng = np.random.default_rng(1)
    cams = {k: rng.integers(0, 256, (3, 6, 5), dtype=np.uint8) for k in ("cam_high", "cam_left_wrist", "cam_right_wrist", "cam_low")}
    o = {"images": cams, "state": rng.uniform(-1, 1, 14), "prompt": "fold"}
    row, _ = parse_observation(o, ALOHA, model, encode)
    np.testing.assert_allclose(row.images["right_wrist_0_rgb"], cams["cam_right_wrist"].transpose(1, 2, 0) / 255 * 2 - 1, atol=1e-6)
    assert all(row.image_masks.values())
    del o["images"]["cam_left_wrist"]
    with pytest.raises(InputError, match="missing camera 'images/cam_left_wrist'"):
        parse_observation(o, ALOHA, model, encode)


@pytest.mark.parametrize(
    "change, needle",
    [
        ({"observation/image": np.zeros((5, 6, 3), np.uint8)}, "expected image shape (6, 5, 3) (or (3, 6, 5)), got (5, 6, 3)"),
        ({"observation/image": np.zeros((6, 5), np.uint8)}, "got (6, 5)"),
        ({"observation/image": np.zeros((6, 5, 3), np.float16)}, "got float16"),
        ({"observation/image": np.full((6, 5, 3), np.nan)}, "NaN or inf"),
        ({"observation/image": [[0]]}, "expected a numpy array"),
        ({"observation/state": np.zeros(7)}, "'observation/state': expected shape (8,), got (7,)"),
        ({"observation/state": np.array([np.inf] + [0.0] * 7)}, "at indices [0]"),
        ({"prompt": "way too long a prompt"}, "more than max_token_len 10"),
        ({"prompt": 5}, "expected str, got int"),
        ({"episode_id": 1.5}, "'episode_id': expected str or int, got float"),
        ({"reset": 1}, "'reset': expected bool"),
        ({"observation/extra": np.zeros(1)}, "unknown observation keys ['observation/extra']"),
    ],
)
def test_bad_fields_name_the_problem(change, needle):
    o = libero_obs(np.random.default_rng(2), **change)
    with pytest.raises(InputError) as ei:
        parse_observation(o, LIBERO, MODEL, encode)
    assert needle in str(ei.value)


def test_control_keys_and_episode_rule():
    o = libero_obs(np.random.default_rng(3), episode_id=np.int64(4), reset=np.bool_(True))
    _, ctl = parse_observation(o, LIBERO, MODEL, encode)
    assert ctl == Control(4, True)
    assert starts_episode(False, None, Control(None, False))  # first observation of a session
    assert not starts_episode(True, None, Control(None, False))
    assert starts_episode(True, "a", Control("a", True))
    assert not starts_episode(True, "a", Control("a", False))
    assert starts_episode(True, "a", Control("b", False))
    assert not starts_episode(True, "a", Control(None, False))  # no id: same episode


def test_session_table_slots_and_capacity():
    now = [0.0]
    t = SessionTable(2, clock=lambda: now[0])
    a, b = t.open(), t.open()
    assert {a.slot, b.slot} == {0, 1} and a.sid != b.sid
    with pytest.raises(CapacityError, match="2 sessions"):
        t.open()
    t.close(a.sid)
    c = t.open()
    assert c.slot == a.slot and len(t) == 2
    assert t.begin_step(c, Control(None, False)) is True
    assert t.begin_step(c, Control(None, False)) is False
    assert t.begin_step(c, Control("x", False)) is True and c.episodes == 2 and c.steps == 3


# -- norm stats ----------------------------------------------------------------------------------
def test_norm_stats_formulas_and_roundtrip(tmp_path):
    rng = np.random.default_rng(4)
    st_ = {k: rng.uniform(0.5, 2, 8).tolist() for k in ("mean", "std")}
    st_["q01"] = rng.uniform(-2, -1, 8).tolist()
    st_["q99"] = rng.uniform(1, 2, 8).tolist()
    ac = {k: (np.array(v[:7]) * 1.3).tolist() for k, v in st_.items()}
    p = tmp_path / "norm_stats.json"
    p.write_text(json.dumps({"norm_stats": {"state": st_, "actions": ac}}))
    with pytest.raises(ValueError, match="no 'mode'"):
        normalize.load_norm_stats(str(p))
    x = rng.uniform(-1, 1, 8)
    for mode in ("zscore", "quantile"):
        ns = normalize.load_norm_stats(str(p), mode)
        y = normalize.normalize(x, ns.state, mode, 16)
        if mode == "zscore":
            want = (x - np.array(st_["mean"])) / (np.array(st_["std"]) + 1e-6)
        else:
            q01, q99 = np.array(st_["q01"]), np.array(st_["q99"])
            want = (x - q01) / (q99 - q01 + 1e-6) * 2 - 1
        np.testing.assert_allclose(y, want, rtol=1e-6)
        np.testing.assert_allclose(normalize.unnormalize(y, ns.state, mode, 16), x, atol=1e-5)
        # the mapping uses the stats: state normalized then padded, actions cut then unnormalized
        row, _ = parse_observation(libero_obs(rng, **{"observation/state": x}), LIBERO, MODEL, encode, ns)
        np.testing.assert_allclose(row.state[:8], want, rtol=1e-6)
        chunk = rng.uniform(-1, 1, (4, 16)).astype(np.float32)
        out = map_actions(chunk, LIBERO, ns, 16)["actions"]
        back = normalize.normalize(out[0].astype(np.float64), ns.actions, mode, 16)
        np.testing.assert_allclose(back, chunk[0, :7], atol=1e-5)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"norm_stats": {"state": st_, "actions": {**ac, "mean": [1.0] * 5}}}))
    ns = normalize.load_norm_stats(str(bad), "zscore")
    with pytest.raises(ValueError, match="length 5, expected 7"):
        map_actions(np.zeros((4, 16), np.float32), LIBERO, ns, 16)


def test_check_compatible_names_the_mismatch():
    with pytest.raises(ValueError, match="state_dim 14 > model action_dim 8"):
        check_compatible(ALOHA, ModelIO(MODEL.cameras, (6, 5), 8, 4, 10))
    with pytest.raises(ValueError, match="maps cameras"):
        check_compatible(LIBERO, ModelIO(("base_0_rgb",), (6, 5), 16, 4, 10))


# -- engine helpers ------------------------------------------------------------------------------
def test_find_batch_axes_gather_scatter():
    def init(n):
        return {"k": jnp.zeros((2, n, 3)), "t": jnp.zeros(n, jnp.int32), "rng": jax.random.key(0), "none": None}

    axes = find_batch_axes(init)
    assert axes == {"k": 1, "t": 0, "rng": SHARED, "none": None}
    rng = np.random.default_rng(5)
    state = {"k": rng.normal(size=(2, 5, 3)).astype(np.float32), "t": np.arange(5, dtype=np.int32),
             "rng": jax.random.key(1), "none": None}
    idx = jnp.asarray([3, 0, 5, 5], jnp.int32)  # two real rows, two padding entries (index 5 = capacity)
    keep = jnp.asarray([True, True, False, False])
    sub = gather_rows(state, axes, idx)
    np.testing.assert_array_equal(np.asarray(sub["k"])[:, :2], state["k"][:, [3, 0]])
    assert sub["k"].shape == (2, 4, 3) and np.asarray(sub["t"])[:2].tolist() == [3, 0]
    new = {"k": jnp.full((2, 4, 3), 9.0), "t": jnp.asarray([30, 40, 50, 60], jnp.int32),
           "rng": jax.random.key(2), "none": None}
    out = scatter_rows(jax.tree.map(jnp.asarray, state), axes, idx, new, keep)
    want_k = state["k"].copy()
    want_k[:, [3, 0]] = 9.0
    np.testing.assert_array_equal(np.asarray(out["k"]), want_k)
    assert np.asarray(out["t"]).tolist() == [40, 1, 2, 30, 4]  # padding entries dropped
    assert jnp.all(jax.random.key_data(out["rng"]) == jax.random.key_data(new["rng"]))
    with pytest.raises(ValueError, match="no single batch axis"):
        find_batch_axes(lambda n: {"x": jnp.zeros((n, n))})
    assert default_buckets(16) == (1, 2, 4, 8, 16) and default_buckets(6) == (1, 2, 4, 6)
    assert default_buckets(1) == (1,)


# -- prompt encoders -----------------------------------------------------------------------------
def test_prompt_encoder_openpi_format(tmp_path):
    import sentencepiece as spm

    from tempofit_jax.config import get_model_config
    from tempofit_jax.models.tokenizer import train_sentencepiece
    from tempofit_jax.serving.prompts import load_encoder

    path = tmp_path / "tok.model"
    train_sentencepiece(["open the drawer", "Task: stack blocks, State: 1 2 3;\nAction: "] * 4, 128, path)
    sp = spm.SentencePieceProcessor(model_file=str(path))
    state = np.array([-1.0, -0.2, 0.3, 0.999], np.float32)
    for pi05 in (False, True):
        cfg = get_model_config("pi05_tiny" if pi05 else "pi0_tiny", max_token_len=64)
        tok, mask = load_encoder(path, cfg)("open the drawer", state)
        if pi05:  # openpi: 256 bins over [-1, 1], "Task: ..., State: ...;\nAction: "
            bins = np.digitize(state, np.linspace(-1, 1, 257)[:-1]) - 1
            text = f"Task: open the drawer, State: {' '.join(map(str, bins))};\nAction: "
            want = [sp.bos_id()] + sp.encode(text)
        else:
            want = [sp.bos_id()] + sp.encode("open the drawer") + sp.encode("\n")
        assert tok.dtype == np.int32 and tok.shape == mask.shape == (64,)
        assert tok[: mask.sum()].tolist() == want and not tok[mask.sum():].any()
        # over-long prompts are an error through the observation mapping, never truncated
        short = ModelIO(MODEL.cameras, (6, 5), 16, 4, 8, cfg.vocab_size)
        enc = load_encoder(path, cfg.replace(max_token_len=8))
        with pytest.raises(InputError, match="exceed max_token_len=8"):
            parse_observation(libero_obs(np.random.default_rng(0), prompt="open the drawer"), LIBERO, short, enc)


def test_launch_argument_errors():
    from tempofit_jax.serving.launch import ServeArgs, make_server

    with pytest.raises(ValueError, match="need --config and --tokenizer"):
        make_server(ServeArgs(random_init=True))
    with pytest.raises(ValueError, match="pass --bundle, --checkpoint or --random-init"):
        make_server(ServeArgs(bundle=None))
    import os

    import jax.numpy as jnp

    from tempofit_jax.determinism import deterministic_flags_in

    jnp.zeros(()).block_until_ready()  # a backend has started: the flags could no longer apply
    if not deterministic_flags_in(os.environ.get("XLA_FLAGS")):
        before = os.environ.get("XLA_FLAGS")
        with pytest.raises(RuntimeError, match=r"ServeArgs.deterministic: a JAX backend has already started"):
            make_server(ServeArgs(deterministic=True))
        assert os.environ.get("XLA_FLAGS") == before  # nothing half-set


def test_load_params_openpi_fixture_both_layouts_and_mismatch():
    from tempofit_jax.convert.paths import fixture_dir
    from tempofit_jax.convert.pipeline import model_config
    from tempofit_jax.convert.tree import ConversionError
    from tempofit_jax.serving.loading import load_params

    d = fixture_dir("pi0")
    cfg = model_config(str(d / "config.json"))
    a = load_params(d / "params", cfg)
    b = load_params(d / "params_nnx_state", cfg)
    wq = a["PaliGemma"]["llm"]["layers"]["attn"]["q_einsum"]["w"]
    np.testing.assert_array_equal(wq, b["PaliGemma"]["llm"]["layers"]["attn"]["q_einsum"]["w"])
    assert wq.shape[0] == cfg.depth
    with pytest.raises(ConversionError, match="missing key 'PaliGemma/llm/final_norm_1/Dense_0/bias'"):
        load_params(d / "params", model_config(str(fixture_dir("pi05") / "config.json")))
