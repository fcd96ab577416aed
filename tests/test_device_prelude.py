"""scripts/device/prelude.sh's pack_out: what a device call writes under $OUT comes back whole.

The device returns at most 8 files from $OUT, named in [A-Za-z0-9._-], at most two folders down;
pack_out must leave such an $OUT alone and pack any other into the one file out.tar, with every
file's bytes intact, and must never pack over an out.tar already there.
"""
import os
import subprocess
import tarfile
from pathlib import Path

import pytest

PRELUDE = Path(__file__).resolve().parents[1] / "scripts" / "device" / "prelude.sh"


def _pack(out: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "NO_INSTALL": "1", "PY": "python3", "OUT": str(out)}
    return subprocess.run(["bash", "-c", f". {PRELUDE} && pack_out"], env=env, capture_output=True,
                          text=True, cwd=PRELUDE.parents[2])


def _write(out: Path, files: dict[str, bytes]) -> None:
    for name, data in files.items():
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_bytes(data)


def _files(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in out.rglob("*") if p.is_file()}


@pytest.mark.parametrize("files", [
    {f"s45_task{i}/results.json": bytes([i]) * (i + 1) for i in range(5)} | {f"log_{i}.txt": b"x" * i for i in range(4)},
    {"a/b/c/deep.json": b"{}", "top.json": b"[]"},     # three folders down: would not come back
    {"bad name.json": b"1", "ok.json": b"2"},          # a space in a name: would not come back
])
def test_pack_out_packs_everything_that_would_not_come_back(tmp_path, files):
    out = tmp_path / "out"
    out.mkdir()
    _write(out, files)
    r = _pack(out)
    assert r.returncode == 0, r.stderr
    left = sorted(p.name for p in out.iterdir())
    assert left == ["out.tar"], left
    with tarfile.open(out / "out.tar") as tar:
        got = {os.path.normpath(m.name): tar.extractfile(m).read() for m in tar.getmembers() if m.isfile()}
    got.pop("gpu.txt", None)  # the prelude's own file (empty where there is no nvidia-smi)
    assert got == files


def test_pack_out_leaves_an_out_that_comes_back_whole(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    files = {f"r_{i}.json": str(i).encode() for i in range(6)} | {"dir/sub/results.json": b"{}"}
    _write(out, files)
    r = _pack(out)
    assert r.returncode == 0, r.stderr
    got = _files(out)
    got.pop("gpu.txt", None)
    assert got == files


def test_pack_out_refuses_to_pack_over_an_out_tar(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    files = {f"r_{i}.json": b"1" for i in range(9)} | {"out.tar": b"earlier"}
    _write(out, files)
    r = _pack(out)
    assert r.returncode == 1
    assert "out.tar exists already" in r.stderr
    got = _files(out)
    got.pop("gpu.txt", None)
    assert got == files
