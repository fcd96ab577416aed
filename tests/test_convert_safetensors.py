"""openpi-PyTorch / LeRobot safetensors: round trips, the written layout against openpi's
converter formulas (re-derived here), and files written independently with safetensors.numpy."""

from __future__ import annotations

import ml_dtypes
import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from tempofit_jax.convert.openpi import load_openpi_params
from tempofit_jax.convert.paths import fixture_dir
from tempofit_jax.convert import pytorch
from tempofit_jax.convert.pytorch import Op, TorchDims, load_torch_params, save_torch_params
from tempofit_jax.convert.tree import ConversionError, flatten, read_param_listing

NAMES = ["pi0", "pi05_asym"]
VIT = "paligemma_with_expert.paligemma.model.vision_tower.vision_model"
LM = "paligemma_with_expert.paligemma.model.language_model"
EX = "paligemma_with_expert.gemma_expert.model"


@pytest.fixture(scope="module")
def fixtures():
    return {n: flatten(load_openpi_params(fixture_dir(n) / "params")) for n in NAMES}


def _dims(name):
    return TorchDims.from_params(read_param_listing(fixture_dir(name) / "params_tree.txt"))


def openpi_state_dict(f: dict, *, embed_key: str, expert_lm_head: bool) -> dict:
    """PyTorch state dict built with the formulas of openpi's convert_jax_model_to_pytorch.py."""
    sd = {}
    img, blk, llm = "PaliGemma/img", "PaliGemma/img/Transformer/encoderblock", "PaliGemma/llm"
    width = f[f"{img}/embedding/bias"].shape[0]
    sd[f"{VIT}.embeddings.patch_embedding.weight"] = f[f"{img}/embedding/kernel"].transpose(3, 2, 0, 1)
    sd[f"{VIT}.embeddings.patch_embedding.bias"] = f[f"{img}/embedding/bias"]
    sd[f"{VIT}.embeddings.position_embedding.weight"] = f[f"{img}/pos_embedding"].reshape(-1, width)
    for i in range(f[f"{blk}/LayerNorm_0/scale"].shape[0]):
        b = f"{VIT}.encoder.layers.{i}"
        sd[f"{b}.layer_norm1.weight"] = f[f"{blk}/LayerNorm_0/scale"][i]
        sd[f"{b}.layer_norm1.bias"] = f[f"{blk}/LayerNorm_0/bias"][i]
        sd[f"{b}.layer_norm2.weight"] = f[f"{blk}/LayerNorm_1/scale"][i]
        sd[f"{b}.layer_norm2.bias"] = f[f"{blk}/LayerNorm_1/bias"][i]
        sd[f"{b}.mlp.fc1.weight"] = f[f"{blk}/MlpBlock_0/Dense_0/kernel"][i].T
        sd[f"{b}.mlp.fc1.bias"] = f[f"{blk}/MlpBlock_0/Dense_0/bias"][i]
        sd[f"{b}.mlp.fc2.weight"] = f[f"{blk}/MlpBlock_0/Dense_1/kernel"][i].T
        sd[f"{b}.mlp.fc2.bias"] = f[f"{blk}/MlpBlock_0/Dense_1/bias"][i]
        att = f"{blk}/MultiHeadDotProductAttention_0"
        for jax_name, t in (("key", "k"), ("value", "v"), ("query", "q")):
            sd[f"{b}.self_attn.{t}_proj.weight"] = f[f"{att}/{jax_name}/kernel"][i].reshape(-1, width).T
            sd[f"{b}.self_attn.{t}_proj.bias"] = f[f"{att}/{jax_name}/bias"][i].reshape(-1, width).reshape(-1)
        sd[f"{b}.self_attn.out_proj.weight"] = f[f"{att}/out/kernel"][i].reshape(-1, width).T
        sd[f"{b}.self_attn.out_proj.bias"] = f[f"{att}/out/bias"][i].reshape(-1, width).reshape(-1)
    sd[f"{VIT}.post_layernorm.weight"] = f[f"{img}/Transformer/encoder_norm/scale"]
    sd[f"{VIT}.post_layernorm.bias"] = f[f"{img}/Transformer/encoder_norm/bias"]
    sd["paligemma_with_expert.paligemma.model.multi_modal_projector.linear.weight"] = f[f"{img}/head/kernel"].T
    sd["paligemma_with_expert.paligemma.model.multi_modal_projector.linear.bias"] = f[f"{img}/head/bias"]
    sd[embed_key] = f[f"{llm}/embedder/input_embedding"]
    pi05 = f"{llm}/final_norm_1/Dense_0/kernel" in f
    for root, sfx in ((LM, ""), (EX, "_1")):
        q_all = f[f"{llm}/layers/attn/q_einsum{sfx}/w"]
        kv_all = f[f"{llm}/layers/attn/kv_einsum{sfx}/w"]
        o_all = f[f"{llm}/layers/attn/attn_vec_einsum{sfx}/w"]
        n, d, h = q_all.shape[1:]
        for i in range(q_all.shape[0]):
            b = f"{root}.layers.{i}"
            sd[f"{b}.self_attn.q_proj.weight"] = q_all[i].transpose(0, 2, 1).reshape(n * h, d)
            sd[f"{b}.self_attn.k_proj.weight"] = kv_all[i, 0, 0].T
            sd[f"{b}.self_attn.v_proj.weight"] = kv_all[i, 1, 0].T
            sd[f"{b}.self_attn.o_proj.weight"] = o_all[i].reshape(n * h, d).transpose(1, 0)
            sd[f"{b}.mlp.gate_proj.weight"] = f[f"{llm}/layers/mlp{sfx}/gating_einsum"][i, 0].T
            sd[f"{b}.mlp.up_proj.weight"] = f[f"{llm}/layers/mlp{sfx}/gating_einsum"][i, 1].T
            sd[f"{b}.mlp.down_proj.weight"] = f[f"{llm}/layers/mlp{sfx}/linear"][i].T
            for jn, tn in (("pre_attention_norm", "input_layernorm"), ("pre_ffw_norm", "post_attention_layernorm")):
                if pi05 and sfx:
                    sd[f"{b}.{tn}.dense.weight"] = f[f"{llm}/layers/{jn}{sfx}/Dense_0/kernel"][i].T
                    sd[f"{b}.{tn}.dense.bias"] = f[f"{llm}/layers/{jn}{sfx}/Dense_0/bias"][i]
                else:
                    sd[f"{b}.{tn}.weight"] = f[f"{llm}/layers/{jn}{sfx}/scale"][i]
        if pi05 and sfx:
            sd[f"{root}.norm.dense.weight"] = f[f"{llm}/final_norm{sfx}/Dense_0/kernel"].T
            sd[f"{root}.norm.dense.bias"] = f[f"{llm}/final_norm{sfx}/Dense_0/bias"]
        else:
            sd[f"{root}.norm.weight"] = f[f"{llm}/final_norm{sfx}/scale"]
    names = ["action_in_proj", "action_out_proj"] + (
        ["time_mlp_in", "time_mlp_out"] if pi05 else ["state_proj", "action_time_mlp_in", "action_time_mlp_out"])
    for name in names:
        sd[f"{name}.weight"] = f[f"{name}/kernel"].T
        sd[f"{name}.bias"] = f[f"{name}/bias"]
    if expert_lm_head:
        vocab = f[f"{llm}/embedder/input_embedding"].shape[0]
        sd["paligemma_with_expert.gemma_expert.lm_head.weight"] = np.zeros(
            (vocab, f[f"{llm}/layers/attn/q_einsum_1/w"].shape[2]), np.float32)
    return {k: np.ascontiguousarray(v) for k, v in sd.items()}


@pytest.mark.parametrize("name", NAMES)
def test_roundtrip_exact(name, fixtures, tmp_path):
    f = fixtures[name]
    save_torch_params(f, tmp_path / "m.safetensors")
    back = flatten(load_torch_params(tmp_path / "m.safetensors", dims=_dims(name)))
    assert back.keys() == f.keys()
    for k, v in f.items():
        assert back[k].dtype == v.dtype
        np.testing.assert_array_equal(back[k], v, err_msg=k)


@pytest.mark.parametrize("name", NAMES)
def test_written_layout_matches_openpi_formulas(name, fixtures, tmp_path):
    save_torch_params(fixtures[name], tmp_path / "m.safetensors")
    got = load_file(str(tmp_path / "m.safetensors"))
    want = openpi_state_dict(fixtures[name], embed_key="paligemma_with_expert.paligemma.lm_head.weight",
                             expert_lm_head=True)
    assert set(got) == set(want)
    for k, v in want.items():
        assert got[k].shape == v.shape, k
        np.testing.assert_array_equal(got[k], v, err_msg=k)


def test_reads_lerobot_style_file(fixtures, tmp_path):
    """'model.' prefix, embed_tokens instead of lm_head, no expert lm_head, mixed bf16/f32 like a
    bf16 PI0Pytorch (norms kept float32)."""
    f = fixtures["pi05_asym"]
    keep32 = lambda k: "norm" in k.lower()  # noqa: E731
    mixed = {k: (v if keep32(k) else v.astype(ml_dtypes.bfloat16)) for k, v in f.items()}
    sd = openpi_state_dict(mixed, embed_key=f"{LM}.embed_tokens.weight", expert_lm_head=False)
    save_file({"model." + k: v for k, v in sd.items()}, str(tmp_path / "model.safetensors"),
              metadata={"format": "pt"})
    back = flatten(load_torch_params(tmp_path, dims=_dims("pi05_asym"), dtype="float32"))
    assert back.keys() == f.keys()
    for k, v in mixed.items():
        assert back[k].dtype == np.float32
        np.testing.assert_array_equal(back[k], v.astype(np.float32), err_msg=k)
    kept = load_torch_params(tmp_path, dims=_dims("pi05_asym"))  # no dtype: each leaf keeps its stored dtype
    assert {k: v.dtype for k, v in flatten(kept).items()} == {k: v.dtype for k, v in mixed.items()}
    bad = dict(sd)
    bad[f"{LM}.layers.1.self_attn.q_proj.weight"] = bad[f"{LM}.layers.1.self_attn.q_proj.weight"].astype(np.float32)
    save_file(bad, str(tmp_path / "mixed_layers.safetensors"))
    with pytest.raises(ConversionError, match="layers.1.self_attn.q_proj.weight is float32 but other tensors"):
        load_torch_params(tmp_path / "mixed_layers.safetensors", dims=_dims("pi05_asym"))


def test_tied_embedding_copies_must_agree(fixtures, tmp_path):
    f = fixtures["pi0"]
    sd = openpi_state_dict(f, embed_key=f"{LM}.embed_tokens.weight", expert_lm_head=True)
    sd["paligemma_with_expert.paligemma.lm_head.weight"] = sd[f"{LM}.embed_tokens.weight"].copy()
    save_file(sd, str(tmp_path / "both.safetensors"))
    back = flatten(load_torch_params(tmp_path / "both.safetensors", dims=_dims("pi0")))
    np.testing.assert_array_equal(back["PaliGemma/llm/embedder/input_embedding"],
                                  f["PaliGemma/llm/embedder/input_embedding"])
    sd["paligemma_with_expert.paligemma.lm_head.weight"] = sd["paligemma_with_expert.paligemma.lm_head.weight"] + 1
    save_file(sd, str(tmp_path / "differ.safetensors"))
    with pytest.raises(ConversionError, match="tied in PaliGemma but differ"):
        load_torch_params(tmp_path / "differ.safetensors", dims=_dims("pi0"))


def test_bfloat16_prefix_and_directory_output(fixtures, tmp_path):
    f = fixtures["pi0"]
    out = save_torch_params(f, tmp_path / "lerobot", dtype="bfloat16", key_prefix="model.")
    got = load_file(str(out / "model.safetensors"))
    assert all(k.startswith("model.") for k in got)
    assert {v.dtype for v in got.values()} == {np.dtype(ml_dtypes.bfloat16)}
    back = flatten(load_torch_params(out, dims=_dims("pi0")))
    for k, v in f.items():
        np.testing.assert_array_equal(back[k].view(np.uint16), v.astype(ml_dtypes.bfloat16).view(np.uint16))


def test_o_proj_matches_openpi_paligemma_formula_when_square():
    """openpi's PaliGemma o_proj formula transpose(2,0,1).reshape(N*H, D) is only valid when
    D == N*H (gemma_2b); there it must equal our general [D, N*H] layout."""
    rng = np.random.default_rng(0)
    n, h = 4, 8
    x = rng.standard_normal((n, h, n * h)).astype(np.float32)
    np.testing.assert_array_equal(Op("o", h).fwd(x), x.transpose(2, 0, 1).reshape(n * h, n * h))
    np.testing.assert_array_equal(Op("o", h).inv(Op("o", h).fwd(x), "k"), x)


def test_wrong_dims_named(fixtures, tmp_path):
    save_torch_params(fixtures["pi0"], tmp_path / "m.safetensors")
    with pytest.raises(ConversionError, match=r"q_proj.weight: axis 0 of shape \(128, 64\) is not a multiple of "
                                              r"head_dim=256"):
        load_torch_params(tmp_path / "m.safetensors")


REAL = {"pi0": "pi0_gemma_2b+gemma_300m+So400m14.txt", "pi05": "pi05_gemma_2b+gemma_300m+So400m14.txt"}
# Shapes of the real PI0Pytorch / HF modules (nn.Linear weight = [out, in]).
REAL_SHAPES = {
    f"{VIT}.embeddings.patch_embedding.weight": (1152, 3, 14, 14),
    f"{VIT}.embeddings.position_embedding.weight": (256, 1152),
    f"{VIT}.encoder.layers.26.self_attn.q_proj.weight": (1152, 1152),
    f"{VIT}.encoder.layers.26.self_attn.k_proj.bias": (1152,),
    f"{VIT}.encoder.layers.26.self_attn.out_proj.weight": (1152, 1152),
    f"{VIT}.encoder.layers.26.mlp.fc1.weight": (4304, 1152),
    f"{VIT}.encoder.layers.26.mlp.fc2.weight": (1152, 4304),
    "paligemma_with_expert.paligemma.model.multi_modal_projector.linear.weight": (2048, 1152),
    "paligemma_with_expert.paligemma.lm_head.weight": (257152, 2048),
    f"{LM}.layers.17.self_attn.q_proj.weight": (2048, 2048),
    f"{LM}.layers.17.self_attn.k_proj.weight": (256, 2048),
    f"{LM}.layers.17.self_attn.v_proj.weight": (256, 2048),
    f"{LM}.layers.17.self_attn.o_proj.weight": (2048, 2048),
    f"{LM}.layers.17.mlp.gate_proj.weight": (16384, 2048),
    f"{LM}.layers.17.mlp.down_proj.weight": (2048, 16384),
    f"{LM}.layers.17.input_layernorm.weight": (2048,),
    f"{EX}.layers.17.self_attn.q_proj.weight": (2048, 1024),
    f"{EX}.layers.17.self_attn.k_proj.weight": (256, 1024),
    f"{EX}.layers.17.self_attn.o_proj.weight": (1024, 2048),
    f"{EX}.layers.17.mlp.up_proj.weight": (4096, 1024),
    f"{EX}.layers.17.mlp.down_proj.weight": (1024, 4096),
    "action_in_proj.weight": (1024, 32),
    "action_out_proj.weight": (32, 1024),
    "paligemma_with_expert.gemma_expert.lm_head.weight": (257152, 1024),
}
REAL_PI0 = {f"{EX}.layers.17.input_layernorm.weight": (1024,), f"{EX}.norm.weight": (1024,),
            "state_proj.weight": (1024, 32), "action_time_mlp_in.weight": (1024, 2048)}
REAL_PI05 = {f"{EX}.layers.17.input_layernorm.dense.weight": (3072, 1024),
             f"{EX}.layers.17.post_attention_layernorm.dense.bias": (3072,),
             f"{EX}.norm.dense.weight": (3072, 1024), "time_mlp_in.weight": (1024, 1024)}


@pytest.mark.parametrize("model", ["pi0", "pi05"])
def test_real_model_layout_from_shapes(model):
    """The 3B layouts, from the listed real param trees (shapes only, nothing allocated)."""
    import jax

    from tempofit_jax.convert.paths import shared_dir

    listing = read_param_listing(shared_dir() / "fixtures" / "openpi" / "param_trees" / REAL[model])
    specs = pytorch.torch_specs(listing)
    got = {k: s for k, s, _, _ in specs}
    assert len(got) == len(specs) == (777 if model == "pi0" else 812)
    for key, shape in {**REAL_SHAPES, **(REAL_PI0 if model == "pi0" else REAL_PI05)}.items():
        assert got[key] == shape, key
    n_listed = sum(int(np.prod(v.shape)) for v in listing.values())
    assert sum(int(np.prod(s)) for s in got.values()) == n_listed + 257152 * 1024
    # and back: with the default TorchDims (real heads) every ours leaf gets its listed shape
    groups = {}
    for key, shape, _, p in specs:
        if p is not None:
            inv = jax.eval_shape(lambda t, p=p, key=key: p.op.inv(t, key), jax.ShapeDtypeStruct(shape, np.float32))
            groups.setdefault(p.path, []).append((p.index, inv.shape))
    for path, members in groups.items():
        lead = tuple(max(ix[a] for ix, _ in members) + 1 for a in range(len(members[0][0])))
        assert {s for _, s in members} == {tuple(listing[path].shape[len(lead):])}, path
        assert lead == tuple(listing[path].shape[: len(lead)]) and len(members) == int(np.prod(lead)), path
