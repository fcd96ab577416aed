"""Demo datasets: write_demos -> meta.json + chunks -> load_chunk / iter_chunks round trip."""

import json
import os

import numpy as np
import pytest

from tempofit_jax.envs import EnvConfig
from tempofit_jax.envs import scene as S
from tempofit_jax.envs.demos import load_chunk, iter_chunks, read_meta, save_chunk, write_demos

N, RES = 6, 16


def _tok(text):
    ids = np.array([len(w) for w in text.split()], np.int32)[:32]
    out = np.zeros(32, np.int32)
    out[:len(ids)] = ids
    return out, np.arange(32) < len(ids)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("demos"))
    meta = write_demos(out, [EnvConfig(task="button_sequence", image_size=RES)], N,
                       batch_size=4, seed=3, tokenizer=_tok, progress=False)
    return out, meta


def test_meta_and_files(dataset):
    out, meta = dataset
    assert read_meta(out) == json.loads(json.dumps(meta))
    t = meta["tasks"]["button_sequence"]
    assert t["simulated"] == N and t["kept"] >= N - 1
    assert len(t["instructions"]) == 6
    assert sum(c["episodes"] for c in meta["chunks"]) == t["kept"]
    assert not [f for f in os.listdir(out) if f.startswith(".tmp")]  # atomic writes only


def test_chunks_are_consistent(dataset):
    out, meta = dataset
    chunks = list(iter_chunks(out))
    assert len(chunks) == len(meta["chunks"]) == 2  # ceil(6 / 4) batches
    T = None
    for c, m in zip(chunks, meta["chunks"]):
        n, T = c["valid"].shape
        assert n == m["episodes"] and c["images"].shape == (n, T, 2, RES, RES, 3)
        assert c["images"].dtype == np.uint8
        np.testing.assert_array_equal(c["valid"].sum(1), c["length"])
        assert c["valid"].sum() == m["frames"]
        for e in range(n):  # valid steps form a prefix; actions are zero after it
            L = c["length"][e]
            assert c["valid"][e, :L].all() and not c["valid"][e, L:].any()
            assert np.all(c["actions"][e, L:] == 0)
            assert np.abs(c["actions"][e, :L]).max() <= 1.0
        assert c["success"].all() and np.all(c["task_id"] == 1)
        for e in range(n):  # tokens are the tokenized instruction of that episode
            text = meta["tasks"]["button_sequence"]["instructions"][c["instruction"][e]]
            np.testing.assert_array_equal(c["tokens"][e], _tok(text)[0])
        # proprio starts at the home pose
        np.testing.assert_allclose(c["proprio"][:, 0, :3], np.broadcast_to(S.HAND_HOME, (n, 3)),
                                   atol=1e-5)
    assert T % 5 == 0


def test_load_chunk_rejects_bad_files(tmp_path, dataset):
    out, meta = dataset
    c = load_chunk(os.path.join(out, meta["chunks"][0]["file"]))
    with pytest.raises(ValueError, match="missing keys"):
        save_chunk(str(tmp_path / "x.npz"), {k: v for k, v in c.items() if k != "actions"})
    bad = dict(c, proprio=c["proprio"][:, :-1])
    save_chunk(str(tmp_path / "y.npz"), bad)
    with pytest.raises(ValueError, match="proprio has shape"):
        load_chunk(str(tmp_path / "y.npz"))


def test_perturbed_dataset(tmp_path):
    """DART-style demos on disk: meta records the perturbation, ``executed`` differs from the
    expert's ``actions`` only in bursts (translation only), and a k-step plan is refused."""
    from tempofit_jax.envs.rollout import ActionPerturbation

    pert = ActionPerturbation(prob=0.2, max_len=3, scale=1.0)
    with pytest.raises(ValueError, match="replan_every=1"):
        write_demos(str(tmp_path / "bad"), [EnvConfig(task="button_sequence", image_size=RES)], 2,
                    tokenizer=_tok, progress=False, perturb=pert)
    meta = write_demos(str(tmp_path / "p"), [EnvConfig(task="button_sequence", image_size=RES, max_steps=40)],
                       3, batch_size=3, seed=1, replan_every=1, tokenizer=_tok, progress=False,
                       keep_failures=True, perturb=pert)
    assert meta["perturb"] == {"prob": 0.2, "max_len": 3, "scale": 1.0, "grip_close": 0.0}
    assert meta["holds"] == "count"
    with pytest.raises(ValueError, match="write_demos: holds='visible'"):
        write_demos(str(tmp_path / "bad_holds"), [EnvConfig(task="button_sequence", image_size=RES)], 2,
                    tokenizer=_tok, progress=False, holds="visible")
    assert not (tmp_path / "bad_holds").exists()  # refused before anything is written
    (c,) = list(iter_chunks(str(tmp_path / "p")))
    v = c["valid"]
    diff = np.any(c["executed"] != c["actions"], -1)
    assert diff[v].any() and not diff[v].all() and not diff[~v].any()
    np.testing.assert_array_equal(c["executed"][..., 3], c["actions"][..., 3])
