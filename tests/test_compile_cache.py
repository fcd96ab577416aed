"""``--compile-cache``: a second process loads what the first compiled (JAX's own cache-hit
event), gives the same result, and a bad directory is refused by field name."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tempofit_jax.compile_cache import enable_compile_cache

SCRIPT = r"""
import json, sys
import jax, jax.numpy as jnp
from jax import monitoring
from tempofit_jax.compile_cache import enable_compile_cache
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # cache even tiny programs
enable_compile_cache(sys.argv[1], field="test")
events = []
monitoring.register_event_listener(lambda name, **kw: events.append(name))
y = jax.jit(lambda x: jnp.cumsum(jnp.sin(x) * 3.0 + x ** 2))(jnp.arange(64.0))
print(json.dumps({"hits": events.count("/jax/compilation_cache/cache_hits"),
                  "misses": events.count("/jax/compilation_cache/cache_misses"), "y": y.tolist()}))
"""


def run_once(cache_dir):
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(cache_dir)], capture_output=True, text=True,
                         timeout=300, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_second_process_loads_the_compiled_program(tmp_path):
    cache = tmp_path / "nested" / "xla"  # created on demand
    first = run_once(cache)
    assert first["hits"] == 0 and first["misses"] >= 1
    assert any(cache.iterdir())
    second = run_once(cache)
    assert second["hits"] >= 1 and second["misses"] == 0
    assert second["y"] == first["y"]


def test_bad_cache_directory_is_refused(tmp_path):
    f = tmp_path / "a_file"
    f.write_text("x")
    with pytest.raises(ValueError, match=r"EvaluateArgs.compile_cache: expected a directory .* got the file"):
        enable_compile_cache(f, field="EvaluateArgs.compile_cache")
    with pytest.raises(ValueError, match=r"DemoArgs.compile_cache: cannot create"):
        enable_compile_cache(f / "sub", field="DemoArgs.compile_cache")
