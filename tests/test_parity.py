"""openpi parity on the shipped fixtures: every output of reference.npz (float32) and one bf16 run."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tempofit_jax import parity


def _shared() -> Path:
    env = os.environ.get("TEMPOFIT_SHARED")
    return Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared"


OPENPI = _shared() / "fixtures" / "openpi"
FIXTURES = ["pi0", "pi05", "pi0_asym", "pi05_asym"]
# Every output the fixtures' README lists (π0.5 adds velocity_adarms_cond).
README_OUTPUTS = {
    "prefix_tokens", "prefix_mask", "prefix_ar_mask", "prefix_attn_mask", "prefix_positions", "prefix_out",
    "kv_cache_k", "kv_cache_v", "velocity_suffix_tokens", "velocity_suffix_mask", "velocity_suffix_ar_mask",
    "velocity_suffix_attn_mask", "velocity_full_attn_mask", "velocity_suffix_positions", "velocity_suffix_out",
    "velocity_v_t", "velocity_v_t_full_forward", "full_attn_mask_uncached", "full_positions_uncached",
    "sample_trajectory_x", "sample_trajectory_v", "sample_times", "sample_actions", "loss", "loss_noise",
    "loss_time", "loss_x_t", "loss_u_t", "loss_v_t",
}


@pytest.mark.parametrize("name", FIXTURES)
def test_float32_parity_all_outputs(name):
    rows = parity.check_fixture(OPENPI / name, "float32")
    names = {r.name for r in rows}
    want = README_OUTPUTS | ({"velocity_adarms_cond"} if name.startswith("pi05") else set()) | {"loss_from_key"}
    assert names == want
    bad = [r for r in rows if not r.ok]
    assert not bad, "\n" + parity.format_table(rows)
    assert all(r.tol == 0.0 for r in rows if r.exact)
    assert all(r.tol == 1e-5 for r in rows if not r.exact)


def test_bfloat16_parity_pi05_asym():
    rows = parity.check_fixture(OPENPI / "pi05_asym", "bfloat16")
    assert {"velocity_v_t", "sample_actions", "loss", "kv_cache_k", "velocity_adarms_cond"} <= {r.name for r in rows}
    assert all(r.ok for r in rows), "\n" + parity.format_table(rows)


def test_comparison_detects_errors():
    import numpy as np

    ref = np.linspace(1.0, 2.0, 100, dtype=np.float32)
    assert parity.compare_arrays("x", ref * (1 + 2e-6), ref, 1e-5).ok
    assert not parity.compare_arrays("x", ref * (1 + 2e-5), ref, 1e-5).ok
    nan = ref.copy()
    nan[3] = np.nan
    assert not parity.compare_arrays("x", nan, ref, 1e-5).ok
    m = np.zeros(5, bool)
    flipped = m.copy()
    flipped[0] = True
    assert not parity.compare_arrays("m", flipped, m, 0.0).ok
    assert parity.compare_arrays("m", m.copy(), m, 0.0).ok
    assert not parity.compare_arrays("s", ref[:-1], ref, 1e-5).ok
    assert not parity.compare_arrays("none", None, ref, 1e-5).ok
