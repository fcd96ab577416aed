"""The committed policy bundle (``tempofit_jax/assets/pi05_small``): complete, the documented
architecture, bfloat16 on disk within 16 MB, and its records agree with its contents."""

import json

import jax
import numpy as np
import pytest

from tempofit_jax.convert.tree import as_flat
from tempofit_jax.eval.bundle import BUNDLE_FILES, load_bundle
from tempofit_jax.eval.demo import BUNDLED_POLICY
from tempofit_jax.models import pi0
from tempofit_jax.train.checkpoint import dir_size_bytes, load_params
from tempofit_jax.train.configs import PI05_SMALL

pytestmark = pytest.mark.skipif(not (BUNDLED_POLICY / "params").exists(), reason="no bundled policy")


@pytest.fixture(scope="module")
def stored():
    return as_flat(load_params(BUNDLED_POLICY / "params", dtype=None))


def _log(run_dir):
    return [json.loads(line) for line in (run_dir / "loss_log.jsonl").read_text().splitlines()]


def test_files_and_size():
    for f in BUNDLE_FILES + ("run_info.json", "train_config.json", "loss_log.jsonl", "loss_curve.png"):
        assert (BUNDLED_POLICY / f).exists(), f
    assert dir_size_bytes(BUNDLED_POLICY / "params") <= 16 * 2**20


def test_params_match_the_config(stored):
    bundle = load_bundle(BUNDLED_POLICY)
    assert bundle.model == PI05_SMALL
    want = as_flat(jax.eval_shape(lambda k: pi0.init_params(PI05_SMALL, k), jax.random.key(0)))
    assert sorted(stored) == sorted(want)
    for k, v in stored.items():
        assert v.shape == want[k].shape, k
        assert str(v.dtype) == "bfloat16", (k, v.dtype)
        assert np.isfinite(np.asarray(v, np.float32)).all(), k


def test_records_agree(stored):
    info = json.loads((BUNDLED_POLICY / "run_info.json").read_text())
    n = sum(int(np.prod(v.shape)) for v in stored.values())
    assert info["param_count"] == n <= 8_000_000
    assert info["export_dtype"] == "bfloat16" and info["model"] == "pi05_small"
    log = _log(BUNDLED_POLICY)
    assert log[-1]["step"] == info["steps"]
    cfg = json.loads((BUNDLED_POLICY / "train_config.json").read_text())
    if cfg.get("init_from"):
        # a fine-tune of earlier stages (stage1_gpu/, stage2_cpu/): it improved on its start,
        # and the first stage learned from scratch (last loss far below its first)
        assert log[-1]["loss"] < log[0]["loss"]
        first = _log(BUNDLED_POLICY / "stage1_gpu")
        assert first[-1]["loss"] < 0.2 * first[0]["loss"]
        assert json.loads((BUNDLED_POLICY / "stage1_gpu" / "run_info.json").read_text())["param_count"] == n
    else:
        assert log[-1]["loss"] < 0.2 * log[0]["loss"]
    norm = json.loads((BUNDLED_POLICY / "norm_stats.json").read_text())["norm_stats"]
    for key in ("state", "actions"):
        lo, hi = np.asarray(norm[key]["q01"]), np.asarray(norm[key]["q99"])
        assert lo.shape == hi.shape == (PI05_SMALL.action_dim,) and (lo <= hi).all()
