"""scripts/convert_checkpoint.py: tyro CLI over the pipeline (in process, plus one real
subprocess for argument parsing and the exit status)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import ml_dtypes
import numpy as np
import pytest

from tempofit_jax.convert.atomic import DestinationExistsError
from tempofit_jax.convert.openpi import load_openpi_params
from tempofit_jax.convert.ours import load_ours
from tempofit_jax.convert.paths import fixture_dir
from tempofit_jax.convert.tree import ConversionError, flatten

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "convert_checkpoint.py"


@pytest.fixture(scope="module")
def cli():
    spec = importlib.util.spec_from_file_location("convert_checkpoint", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses resolve their module through sys.modules
    spec.loader.exec_module(mod)
    return mod


def test_cli_chain_with_config_validation(cli, tmp_path, capsys):
    name = "pi05_asym"
    cfg = str(fixture_dir(name) / "config.json")
    ref = flatten(load_openpi_params(fixture_dir(name) / "params"))
    assert cli.main(cli.Args(src=str(fixture_dir(name) / "params"), dst=str(tmp_path / "m.safetensors"),
                             config=cfg, dtype="bfloat16", progress=False)) == 0
    assert "wrote" in capsys.readouterr().out
    assert cli.main(cli.Args(src=str(tmp_path / "m.safetensors"), dst=str(tmp_path / "ours"), dst_format="ours",
                             config=cfg, dtype="float32", progress=False)) == 0
    params, meta = load_ours(tmp_path / "ours")
    assert meta["dtype"] == "float32"
    for k, v in flatten(params).items():
        np.testing.assert_array_equal(v, ref[k].astype(ml_dtypes.bfloat16).astype(np.float32))
    with pytest.raises(DestinationExistsError):
        cli.main(cli.Args(src=str(tmp_path / "ours"), dst=str(tmp_path / "m.safetensors"), progress=False))
    # a config whose dims differ from the checkpoint is refused, naming the mismatch
    with pytest.raises(ConversionError, match="wrong shape at"):
        cli.main(cli.Args(src=str(tmp_path / "ours"), dst=str(tmp_path / "o2"), dst_format="openpi",
                          config=str(fixture_dir("pi05") / "config.json"), progress=False))
    assert not (tmp_path / "o2").exists()


def test_cli_subprocess_refuses_existing_destination(tmp_path):
    dst = tmp_path / "exists"
    dst.mkdir()
    proc = subprocess.run([sys.executable, str(SCRIPT), "--src", str(fixture_dir("pi0") / "params"),
                           "--dst", str(dst), "--dst-format", "ours", "--src-format", "openpi"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert "exists; pass force=True (--force)" in proc.stderr
    assert list(dst.iterdir()) == []
