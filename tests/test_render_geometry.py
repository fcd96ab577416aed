"""Ray-geometry kernel of envs/render.py against MuJoCo's own geometry.

References: `mujoco.mj_ray` (C, float64) at many random rays for every primitive type, and
MuJoCo's OpenGL segmentation image (run in a subprocess with MUJOCO_GL=egl) for the camera
model (pose, -z viewing axis, y up, fovy, aspect, orthographic extent).
"""

import os
import subprocess
import sys
from types import SimpleNamespace

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from tempofit_jax.envs.render import make_camera_caster, make_ray_caster

_TYPES = ["plane", "sphere", "capsule", "ellipsoid", "cylinder", "box"]


def _scene_xml(seed: int = 0) -> str:
    """Two random-pose geoms of every non-plane type on free bodies, a floor, a sized tilted
    plane, and geoms that must be invisible (group 3, alpha 0)."""
    rng = np.random.default_rng(seed)
    sizes = {"sphere": lambda: f"{rng.uniform(.08, .2):.3f}",
             "capsule": lambda: f"{rng.uniform(.05, .12):.3f} {rng.uniform(.08, .2):.3f}",
             "cylinder": lambda: f"{rng.uniform(.05, .15):.3f} {rng.uniform(.08, .2):.3f}",
             "ellipsoid": lambda: " ".join(f"{v:.3f}" for v in rng.uniform(.06, .2, 3)),
             "box": lambda: " ".join(f"{v:.3f}" for v in rng.uniform(.05, .2, 3))}
    bodies, k = [], 0
    for t, size in sizes.items():
        for _ in range(2):
            x, y = (k % 4) * 0.6 - 0.9, (k // 4) * 0.6 - 0.6
            z = rng.uniform(0.25, 0.6)
            e = " ".join(f"{v:.1f}" for v in rng.uniform(-180, 180, 3))
            bodies.append(f'<body pos="{x:.2f} {y:.2f} {z:.2f}" euler="{e}"><freejoint/>'
                          f'<geom name="{t}{k}" type="{t}" size="{size()}" '
                          f'rgba="{rng.uniform():.2f} {rng.uniform():.2f} .5 1"/></body>')
            k += 1
    return f"""
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <camera name="front" pos="0.1 -2.6 1.4" xyaxes="1 0.05 0 -0.02 0.5 1"/>
    <camera name="top" pos="0.2 0.1 3.0" fovy="60" euler="8 -6 25"/>
    <camera name="ortho" pos="0 -1.5 2.0" xyaxes="1 0 0 0 0.8 0.6" projection="orthographic"
            fovy="2.2"/>
    <geom name="floor" type="plane" size="0 0 0.1" rgba=".8 .8 .8 1"/>
    <geom name="panel" type="plane" size=".4 .3 .1" pos="0.3 1.1 0.5" euler="70 0 10"/>
    <geom name="hidden_group" type="box" size=".3 .3 .3" pos="0 -1.7 1.0" group="3"/>
    <geom name="hidden_alpha" type="sphere" size=".3" pos="0 -1.9 1.2" rgba="1 0 0 0"/>
    {''.join(bodies)}
  </worldbody>
</mujoco>"""


@pytest.fixture(scope="module")
def scene():
    m = mujoco.MjModel.from_xml_string(_scene_xml())
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return m, d


def _mj_ray(m, d, origins, dirs):
    """float64 reference: (dist, geom id, outward normal) per ray; groups 0-2 visible."""
    group = np.array([1, 1, 1, 0, 0, 0], np.uint8)
    t = np.empty(len(origins))
    g = np.empty(len(origins), int)
    n = np.zeros((len(origins), 3))
    for i, (o, v) in enumerate(zip(origins, dirs)):
        gid = np.zeros(1, np.int32)
        nn = np.zeros(3)
        t[i] = mujoco.mj_ray(m, d, o, v, group, 1, -1, gid, nn)
        g[i] = gid[0] if t[i] >= 0 else -1
        n[i] = nn
    return t, g, n


@pytest.fixture(scope="module")
def small_cast(scene):
    """One caster (and so one compile per input layout) for the 64-ray tests."""
    return make_ray_caster(scene[0])


@pytest.fixture(scope="module")
def ray_results(scene):
    """4000 rays: aimed at random visible geoms from outside, random directions from anywhere
    (also below the floor and inside solids), non-unit direction vectors included."""
    m, d = scene
    rng = np.random.default_rng(1)
    n = 4000
    vis = [g for g in range(m.ngeom) if m.geom_group[g] < 3 and m.geom_rgba[g][3] > 0]
    origins = rng.uniform(-1.6, 1.6, (n, 3))
    origins[:, 2] = rng.uniform(-0.3, 1.8, n)
    targets = d.geom_xpos[rng.choice(vis, n)] + rng.normal(0, 0.12, (n, 3))
    dirs = targets - origins
    rand = rng.random(n) < 0.25
    dirs[rand] = rng.normal(size=(rand.sum(), 3))
    inside = rng.random(n) < 0.08                    # origins at geom centres: exit hits
    origins[inside] = d.geom_xpos[rng.choice(vis[2:], inside.sum())]
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    dirs *= rng.uniform(0.5, 2.0, (n, 1))            # mj_ray returns x in units of |vec|
    cast = make_ray_caster(m, ray_chunk=1000)
    ours = cast(mjx.put_data(m, d), origins, dirs)
    ours = tuple(np.asarray(x) for x in ours)
    return origins, dirs, ours, _mj_ray(m, d, origins, dirs)


def _explained_mismatch(m, d, i, origins, dirs, ours, ref):
    """A geom-id disagreement is only acceptable at a numerical tie or a grazing hit."""
    t, g, _ = ours
    rt, rg, rn = ref
    if g[i] >= 0 and rg[i] >= 0:
        return abs(t[i] - rt[i]) < 1e-3
    nrm = rn[i] if rg[i] >= 0 else ours[2][i]
    v = dirs[i] / np.linalg.norm(dirs[i])
    return abs(np.dot(nrm, v)) < 0.05


def test_hit_ids_match_mj_ray(scene, ray_results):
    m, d = scene
    origins, dirs, ours, ref = ray_results
    bad = np.nonzero(ours[1] != ref[1])[0]
    assert len(bad) <= 4, f"{len(bad)} geom-id mismatches out of {len(origins)}"
    for i in bad:
        assert _explained_mismatch(m, d, i, origins, dirs, ours, ref), (
            i, ours[1][i], ref[1][i], ours[0][i], ref[0][i])
    assert np.all(np.isinf(ours[0][ours[1] < 0]))
    hidden = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
              for n in ("hidden_group", "hidden_alpha")]
    assert not np.isin(ours[1], hidden).any()


@pytest.mark.parametrize("gtype", _TYPES)
def test_distances_and_normals_match_mj_ray(scene, ray_results, gtype):
    m, _ = scene
    _, _, (t, g, n), (rt, rg, rn) = ray_results
    code = int(getattr(mujoco.mjtGeom, f"mjGEOM_{gtype.upper()}"))
    sel = (g == rg) & (rg >= 0) & (m.geom_type[np.maximum(rg, 0)] == code)
    assert sel.sum() >= 40, f"only {sel.sum()} {gtype} hits sampled"
    np.testing.assert_allclose(t[sel], rt[sel], atol=1e-4, rtol=0)
    dots = np.sum(n[sel] * rn[sel], axis=1)
    assert dots.min() > 0.999, (gtype, dots.min())


def test_exit_hits_from_inside_and_plane_backface(scene, small_cast):
    """Origins inside solids hit the exit surface (as mj_ray); planes are one-sided."""
    m, d = scene
    sphere = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "sphere0")
    o = np.tile([[0.0, 0.0, -0.5]], (64, 1))
    o[0] = d.geom_xpos[sphere]
    v = np.tile([[0.0, 0.05, 1.0]], (64, 1))
    v[0] = [0.0, 0.0, 1.0]
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    h = small_cast(mjx.put_data(m, d), o, v)
    assert int(h.geom_id[0]) == sphere
    np.testing.assert_allclose(float(h.dist[0]), m.geom_size[sphere][0], atol=1e-5)
    rt, rg, _ = _mj_ray(m, d, o, v)
    # from below the floor: passes through the floor's back face, then whatever mj_ray sees
    assert int(h.geom_id[1]) == rg[1] and int(h.geom_id[1]) != 0


def test_mjdata_layout_and_mjx_data_agree(scene, small_cast):
    """mujoco.MjData (geom_xmat [ngeom,9], float64), mjx.Data and a plain namespace give the
    same hits."""
    m, d = scene
    cast = small_cast
    rng = np.random.default_rng(5)
    o = np.tile([[0.0, -2.5, 1.0]], (64, 1))
    v = rng.normal([0, 1, -0.3], 0.3, (64, 3))
    a = cast(d, o, v)
    assert d.geom_xmat.shape == (m.ngeom, 9)
    b = cast(mjx.put_data(m, d), o, v)
    ns = cast(SimpleNamespace(geom_xpos=d.geom_xpos, geom_xmat=d.geom_xmat.reshape(-1, 3, 3)),
              o, v)
    np.testing.assert_array_equal(np.asarray(a.dist), np.asarray(ns.dist))
    np.testing.assert_array_equal(np.asarray(a.geom_id), np.asarray(b.geom_id))
    np.testing.assert_allclose(np.asarray(a.dist), np.asarray(b.dist), rtol=1e-6)
    assert (np.asarray(a.geom_id) >= 0).sum() > 32


_GL_SCRIPT = r"""
import sys, mujoco, numpy as np
xml, h, w, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
m = mujoco.MjModel.from_xml_string(xml); d = mujoco.MjData(m); mujoco.mj_forward(m, d)
r = mujoco.Renderer(m, h, w); r.enable_segmentation_rendering()
seg = []
for cam in sys.argv[5:]:
    r.update_scene(d, cam); s = r.render()
    seg.append(np.where(s[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), s[..., 0], -1))
np.save(out, np.stack(seg))
"""


def test_camera_model_matches_mujoco_opengl_segmentation(scene, tmp_path):
    """Per-pixel geom ids of our pixel rays vs MuJoCo's rasterized segmentation image."""
    m, d = scene
    cams, h, w = ["front", "top", "ortho"], 36, 52
    out = tmp_path / "seg.npy"
    env = dict(os.environ, MUJOCO_GL="egl")
    proc = subprocess.run([sys.executable, "-c", _GL_SCRIPT, _scene_xml(), str(h), str(w),
                           str(out), *cams], env=env, capture_output=True, text=True,
                          timeout=120)
    if proc.returncode != 0:
        pytest.skip(f"MuJoCo OpenGL (EGL) renderer unavailable: {proc.stderr[-300:]}")
    ref = np.load(out)
    ours = np.asarray(make_camera_caster(m, cams, h, w, pixel_chunk=None)(d).geom_id)
    assert ours.shape == ref.shape == (3, h, w)
    for c, cam in enumerate(cams):
        agree = (ours[c] == ref[c]).mean()
        # tessellated curved geoms in GL differ from analytic silhouettes by ~1 px at edges
        assert agree > 0.985, (cam, agree)
        assert len(np.unique(ref[c])) >= 4, cam          # the view really shows several geoms
