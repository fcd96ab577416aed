"""The GPU determinism switch (``tempofit_jax/determinism.py``): the XLA_FLAGS it writes, what it
refuses, and that XLA accepts the flags (a misspelt flag aborts the process that starts a backend)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import pytest

from tempofit_jax.determinism import (DETERMINISTIC_XLA_FLAGS, backends_started, deterministic_flags_in,
                                      enable_deterministic, merge_xla_flags)
from tempofit_jax.train.runinfo import run_environment

WANT = [f"{n}={v}" for n, v in DETERMINISTIC_XLA_FLAGS]


def test_merge_appends_keeps_and_refuses():
    assert merge_xla_flags(None).split() == WANT
    assert merge_xla_flags("  ").split() == WANT
    # the caller's flags stay, in their order; a wanted flag already set alike is not repeated
    got = merge_xla_flags("--xla_dump_to=/tmp/d --xla_gpu_autotune_level=0 --xla_cpu_enable_fast_math=false")
    assert got.split() == ["--xla_dump_to=/tmp/d", "--xla_gpu_autotune_level=0", "--xla_cpu_enable_fast_math=false",
                           "--xla_gpu_deterministic_ops=true"]
    assert merge_xla_flags(got) == got  # idempotent
    with pytest.raises(ValueError, match=r"EvaluateArgs.deterministic: determinism needs "
                                         r"--xla_gpu_autotune_level=0, but XLA_FLAGS sets --xla_gpu_autotune_level=4"):
        merge_xla_flags("--xla_gpu_autotune_level=4", field="EvaluateArgs.deterministic")
    with pytest.raises(ValueError, match=r"--xla_gpu_deterministic_ops=true, but XLA_FLAGS sets "
                                         r"--xla_gpu_deterministic_ops \(no value\)"):
        merge_xla_flags("--xla_gpu_deterministic_ops")  # a bare flag is not the value asked for


def test_flags_in_reads_the_last_setting():
    assert deterministic_flags_in(" ".join(WANT))
    assert not deterministic_flags_in(None) and not deterministic_flags_in(WANT[0])
    assert not deterministic_flags_in(" ".join(WANT) + " --xla_gpu_autotune_level=2")  # the last one counts
    assert deterministic_flags_in("--xla_gpu_autotune_level=2 " + " ".join(WANT))


def test_refused_once_a_backend_runs(monkeypatch):
    jax.numpy.zeros(1).block_until_ready()
    assert backends_started()
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/x")
    with pytest.raises(RuntimeError, match=r"probe --deterministic: a JAX backend has already started.*"
                                           r"XLA_FLAGS='--xla_dump_to=/tmp/x --xla_gpu_deterministic_ops=true "
                                           r"--xla_gpu_autotune_level=0'"):
        enable_deterministic(True, field="probe --deterministic")
    assert os.environ["XLA_FLAGS"] == "--xla_dump_to=/tmp/x"  # nothing half-set
    assert enable_deterministic(False) is False and os.environ["XLA_FLAGS"] == "--xla_dump_to=/tmp/x"
    monkeypatch.setenv("XLA_FLAGS", " ".join(WANT))  # exported before the start: in effect, accepted
    assert enable_deterministic(True) is True and os.environ["XLA_FLAGS"] == " ".join(WANT)


def test_environment_record():
    e = run_environment()
    assert (e["jax"], e["backend"], e["device_count"]) == (jax.__version__, jax.default_backend(), len(jax.devices()))
    assert e["device_kind"] == sorted({d.device_kind for d in jax.devices()})
    assert e["deterministic"] == deterministic_flags_in(os.environ.get("XLA_FLAGS"))
    import flax
    import mujoco
    assert e["packages"]["flax"] == flax.__version__ and e["packages"]["mujoco"] == mujoco.__version__
    assert e["cpu"].endswith(f"{os.cpu_count()} threads)")
    json.dumps(e)  # goes into results.json as it is


def test_a_fresh_process_runs_with_the_flags():
    """Before any backend: the flags go into XLA_FLAGS, XLA parses them (an unknown flag would
    abort the child with 'Unknown flag in XLA_FLAGS') and the run records them."""
    code = ("import jax, json; from tempofit_jax.determinism import enable_deterministic; "
            "from tempofit_jax.train.runinfo import run_environment; "
            "assert enable_deterministic(True); x = jax.jit(lambda a: a @ a.T)(jax.numpy.ones((4, 3))); "
            "e = run_environment(); print(json.dumps([float(x.sum()), e['deterministic'], e['xla_flags']]))")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    total, det, flags = json.loads(out.stdout.strip().splitlines()[-1])
    assert total == 48.0 and det is True and flags.split() == WANT
    # the same child with a misspelt flag dies: XLA really reads what the switch writes
    env["XLA_FLAGS"] = "--xla_gpu_determinstic_ops=true"
    bad = subprocess.run([sys.executable, "-c", "import jax; jax.numpy.ones(1).block_until_ready()"], env=env,
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "Unknown flag" in bad.stderr


def test_bench_parses_evaluate_args_after_separator(monkeypatch):
    """scripts/bench_determinism.py: evaluate's own ``--`` flags go after a bare ``--`` (the option
    parser would take them for its own) or into ``--eval-args=``; both at once, or an empty tail,
    is refused."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "bench_determinism", Path(__file__).resolve().parents[1] / "scripts" / "bench_determinism.py")
    bench = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, bench)  # dataclasses and tyro look the module up there
    spec.loader.exec_module(bench)
    a = bench.parse(["--reps", "3", "--", "--tasks", "cup_shell_game", "--custom", "v:layers=9-11,load=v"])
    assert (a.reps, a.eval_args) == (3, "--tasks cup_shell_game --custom v:layers=9-11,load=v")
    assert bench.parse(["--eval-args=--tasks two_drawers"]).eval_args == "--tasks two_drawers"
    with pytest.raises(ValueError, match="after '--' or in --eval-args, not both"):
        bench.parse(["--eval-args=--tasks x", "--", "--tasks", "y"])
    with pytest.raises(ValueError, match="no evaluate.py arguments after '--'"):
        bench.parse(["--reps", "1", "--"])
    assert bench.ARMS == ("autotuned", "deterministic")
