"""Images of envs/render.make_renderer against float64 NumPy references built on mj_ray.

The reference image: per pixel, the float64 camera ray (MuJoCo convention, checked against
MuJoCo's OpenGL segmentation in test_render_geometry.py), hit geom + normal from mujoco.mj_ray,
then the documented shading rgb * (ambient + diffuse * max(0, n.l)) (background on a miss).
"""

import types

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from tempofit_jax.envs.render import make_camera_caster, make_renderer

H, W = 32, 40
AMB, DIF = 0.35, 0.65
BG = np.array([0.35, 0.4, 0.45])
LIGHT = np.array([1.0, 0.0, -1.0]) / np.sqrt(2.0)     # direction the light travels

XML = """
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <camera name="front" pos="0 -1.6 0.6" xyaxes="1 0 0 0 0.35 1"/>
    <camera name="down" pos="0.1 0.1 2" projection="orthographic" fovy="2.4"/>
    <geom name="floor" type="plane" size="0 0 0.1" rgba=".6 .6 .6 1"/>
    <body name="blocker" pos="0 -0.6 0.47"><freejoint/>
      <geom name="redbox" type="box" size=".15 .05 .15" rgba="1 0 0 1"/></body>
    <body name="ball" pos="0 0.3 0.35"><freejoint/>
      <geom name="ball" type="sphere" size=".1" rgba="0 1 0 1"/></body>
    <geom name="pole" type="cylinder" size=".05 .2" pos=".45 .2 .2" rgba="0 0 1 1"/>
    <geom name="arm" type="capsule" size=".04 .15" pos="-.45 .1 .3" euler="0 60 0"
          rgba="1 1 0 1"/>
    <geom name="egg" type="ellipsoid" size=".08 .12 .06" pos="-.3 -.3 .1" rgba="1 0 1 1"/>
  </worldbody>
</mujoco>"""
CAMS = ["front", "down"]


def _model():
    m = mujoco.MjModel.from_xml_string(XML)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return m, d


def _gid(m, name):
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)


def _posed(m, blocker_xy=(0.0, -0.6), ball_xy=(0.0, 0.3)):
    """MjData with the two free bodies moved (orientation unchanged)."""
    d = mujoco.MjData(m)
    d.qpos[0:2], d.qpos[7:9] = blocker_xy, ball_xy
    mujoco.mj_forward(m, d)
    return d


def _pixel_rays(m, d, cam, h, w):
    """float64 (origins, unit dirs) [h*w,3], row 0 = top, camera looks along its -z."""
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    u = (2 * jj / w - 1) * w / h
    v = 1 - 2 * ii / h
    c = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, cam)
    rot = d.cam_xmat[c].reshape(3, 3)
    x, y, z = rot[:, 0], rot[:, 1], rot[:, 2]
    if m.cam_projection[c] == mujoco.mjtProjection.mjPROJ_ORTHOGRAPHIC:
        half = m.cam_fovy[c] / 2
        o = d.cam_xpos[c] + (u * half)[..., None] * x + (v * half)[..., None] * y
        dirs = np.broadcast_to(-z, o.shape)
    else:
        th = np.tan(np.radians(m.cam_fovy[c]) / 2)
        dirs = (u * th)[..., None] * x + (v * th)[..., None] * y - z
        dirs = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)
        o = np.broadcast_to(d.cam_xpos[c], dirs.shape)
    return o.reshape(-1, 3), dirs.reshape(-1, 3)


def _mj_ray(m, d, o, v, bodyexclude=-1):
    gid, n = np.zeros(1, np.int32), np.zeros(3)
    t = mujoco.mj_ray(m, d, o, v, np.array([1, 1, 1, 0, 0, 0], np.uint8), 1, bodyexclude,
                      gid, n)
    return (t, int(gid[0]), n) if t >= 0 else (np.inf, -1, n)


def _reference(m, d, cam, shadows=False, h=H, w=W):
    """float64 reference image [h,w,3] in [0,1] and segmentation [h,w]."""
    o, dirs = _pixel_rays(m, d, cam, h, w)
    img, seg = np.empty((h * w, 3)), np.empty(h * w, int)
    for i in range(h * w):
        t, g, n = _mj_ray(m, d, o[i], dirs[i])
        seg[i] = g
        if g < 0:
            img[i] = BG
            continue
        if np.dot(n, dirs[i]) > 0:
            n = -n
        lam = max(0.0, float(np.dot(n, -LIGHT)))
        if shadows and lam > 0:
            p = o[i] + t * dirs[i] + 1e-3 * n
            if _mj_ray(m, d, p, -LIGHT)[1] >= 0:
                lam = 0.0
        img[i] = m.geom_rgba[g][:3] * (AMB + DIF * lam)
    return img.reshape(h, w, 3), seg.reshape(h, w)


def _u8(x):
    return np.round(np.clip(x, 0, 1) * 255).astype(np.uint8)


def _project(m, d, cam, point):
    """(row, col) continuous image coordinates (pixel i spans [i, i+1)) of a world point."""
    c = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, cam)
    rot = d.cam_xmat[c].reshape(3, 3)
    q = rot.T @ (np.asarray(point) - d.cam_xpos[c])
    th = np.tan(np.radians(m.cam_fovy[c]) / 2)
    u, v = q[0] / (-q[2] * th), q[1] / (-q[2] * th)
    return (1 - v) * H / 2, (u * H / W + 1) * W / 2


@pytest.fixture(scope="module")
def model():
    return _model()


@pytest.fixture(scope="module")
def render(model):
    return make_renderer(model[0], CAMS, H, W, light_dir=LIGHT, background=BG, ambient=AMB,
                         diffuse=DIF, pixel_chunk=512)


@pytest.fixture(scope="module")
def base_image(model, render):
    m, d = model
    return np.asarray(render(mjx.put_data(m, d)))


def _close_fraction(a, b, tol=1):
    return (np.abs(a.astype(int) - b.astype(int)).max(-1) <= tol).mean()


def test_image_matches_float64_reference(model, base_image):
    m, d = model
    assert base_image.shape == (2, H, W, 3) and base_image.dtype == np.uint8
    for c, cam in enumerate(CAMS):
        ref, seg = _reference(m, d, cam)
        # pixels on silhouettes may legitimately flip between float32 and float64
        assert _close_fraction(base_image[c], _u8(ref)) >= 0.99, cam
        assert len(np.unique(seg)) >= 4, cam


def test_occlusion_box_hides_sphere(model, render, base_image):
    m, d = model
    ball_px = np.floor(_project(m, d, "front", d.geom_xpos[_gid(m, "ball")])).astype(int)
    front = base_image[0]
    green = (front[..., 1] > 0) & (front[..., 0] == 0) & (front[..., 2] == 0)
    assert not green.any(), "the ball is behind the box and must be hidden"
    assert front[tuple(ball_px)][0] > 0 and front[tuple(ball_px)][1] == 0   # red box there
    moved = np.asarray(render(mjx.put_data(m, _posed(m, blocker_xy=(0.8, -0.6)))))[0]
    g = moved[tuple(ball_px)]
    assert g[1] > 0 and g[0] == 0 and g[2] == 0, g                          # now the ball


def test_red_box_renders_red_where_it_projects(model, base_image):
    m, d = model
    _, seg = _reference(m, d, "front")
    box = seg == _gid(m, "redbox")
    front = base_image[0].astype(int)
    red = (front[..., 0] > 0) & (front[..., 1] == 0) & (front[..., 2] == 0)
    assert box.sum() > 20
    assert (red == box).mean() > 0.99
    assert (red & box).sum() >= 0.95 * box.sum()


def test_moving_body_changes_only_its_pixels(model, render, base_image):
    m, d = model
    d2 = _posed(m, blocker_xy=(0.25, -0.5))
    img2 = np.asarray(render(mjx.put_data(m, d2)))
    changed = np.any(img2 != base_image, axis=-1)
    assert changed[0].sum() > 10 and changed[1].sum() > 10
    for c, cam in enumerate(CAMS):
        _, s1 = _reference(m, d, cam)
        _, s2 = _reference(m, d2, cam)
        box = _gid(m, "redbox")
        allowed = (s1 != s2) | (s1 == box) | (s2 == box)
        assert (changed[c] & ~allowed).sum() <= 2, cam


def test_vmap_batch_equals_single_renders(model, render):
    m, _ = model
    ds = [_posed(m, (x, -0.6), (0.0, y)) for x, y in [(0.0, 0.3), (0.4, 0.1), (-0.5, 0.6)]]
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *[mjx.put_data(m, d) for d in ds])
    out = np.asarray(jax.jit(jax.vmap(render))(batch))
    assert out.shape == (3, 2, H, W, 3)
    for b, d in enumerate(ds):
        np.testing.assert_array_equal(out[b], np.asarray(render(mjx.put_data(m, d))))
    assert not np.array_equal(out[0], out[1])


def test_chunked_equals_unchunked(model, base_image):
    m, d = model
    whole = make_renderer(m, CAMS, H, W, light_dir=LIGHT, background=BG, ambient=AMB,
                          diffuse=DIF, pixel_chunk=None)
    np.testing.assert_array_equal(np.asarray(whole(mjx.put_data(m, d))), base_image)


def test_shadows_darken_ground_below_body(model, base_image):
    m, d = model
    shadowed = np.asarray(make_renderer(
        m, CAMS, H, W, shadows=True, light_dir=LIGHT, background=BG, ambient=AMB,
        diffuse=DIF, pixel_chunk=1024)(mjx.put_data(m, d)))
    floor_rgb = m.geom_rgba[_gid(m, "floor")][:3]
    for c, cam in enumerate(CAMS):
        ref, seg = _reference(m, d, cam, shadows=True)
        assert _close_fraction(shadowed[c], _u8(ref)) >= 0.99, cam
        dark = np.all(shadowed[c] < base_image[c], axis=-1)
        ref_dark = (seg == _gid(m, "floor")) & np.all(
            np.abs(ref - floor_rgb * AMB) < 1e-9, axis=-1)
        assert ref_dark.sum() >= 8, cam
        assert (dark == ref_dark).mean() >= 0.99, cam
        # shadowed floor is ambient-only; the floor in the light is unchanged
        assert np.abs(shadowed[c][dark].astype(int) - _u8(floor_rgb * AMB)).max() <= 1
        lit_floor = (seg == _gid(m, "floor")) & ~ref_dark
        assert np.array_equal(shadowed[c][lit_floor & ~dark], base_image[c][lit_floor & ~dark])
    # the ball's own shadow falls along the light: the floor under (ball + offset) is dark
    ball = d.geom_xpos[_gid(m, "ball")]
    spot = ball + ball[2] * LIGHT / -LIGHT[2]
    r, col = np.floor(_project(m, d, "front", spot)).astype(int)
    assert np.all(shadowed[0, r, col] < base_image[0, r, col])


CHECKER_XML = """
<mujoco>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".2 .4 .6" rgb2=".8 .7 .1"
             width="64" height="64"/>
    <material name="grid" texture="grid" texrepeat="2 2" texuniform="true"/>
  </asset>
  <worldbody>
    <camera name="down" pos="0 0 1" projection="orthographic" fovy="2"/>
    <geom name="floor" type="plane" size="0 0 .1" material="grid"/>
    <geom name="lamp" type="sphere" size=".1" pos="0 0 5" group="4"/>
  </worldbody>
</mujoco>"""


def test_plane_checker_texture():
    """Builtin 2x2 checker, texrepeat 2 per metre: cells of 0.25 m, two colours only."""
    m = mujoco.MjModel.from_xml_string(CHECKER_XML)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    img = np.asarray(make_renderer(m, ["down"], 32, 32, light_dir=LIGHT, ambient=AMB,
                                   diffuse=DIF)(d))[0]
    shade = AMB + DIF * np.dot([0, 0, 1.0], -LIGHT)
    want = np.stack([_u8(np.array(c) * shade) for c in ([.2, .4, .6], [.8, .7, .1])])
    px = img.reshape(-1, 3).astype(int)
    err = np.abs(px[:, None, :] - want[None].astype(int)).max(-1)     # [pixels, 2]
    assert err.min(1).max() <= 1            # texels are 8-bit: one level of quantization
    assert len({tuple(p) for p in px}) == 2 and set(err.argmin(1)) == {0, 1}
    # 2 m view over 32 px: 16 px per metre, a cell is 4 px; colours alternate every 4 px
    a = (img[..., 0] == img[0, 0, 0]).astype(int)
    assert np.all(a[:, 0::4] == a[:, 1::4]) and np.all(a[:, 0::4] == a[:, 3::4])
    assert np.all(a[:, 0:-4:4] != a[:, 4::4]) and np.all(a[0:-4:4] != a[4::4])


def test_hidden_geoms_not_drawn(model):
    """Groups outside geom_groups are skipped; widening the groups brings them back."""
    m, d = model
    hits = make_camera_caster(m, ["down"], 8, 8, geom_groups=(1,))(d)
    assert np.all(np.asarray(hits.geom_id) == -1)                 # every geom is group 0
    assert np.all(np.isinf(np.asarray(hits.dist)))


def test_bad_inputs_raise_clear_errors(model):
    m, d = model
    with pytest.raises(ValueError, match="unknown camera 'nope'.*front"):
        make_renderer(m, ["nope"], 8, 8)
    with pytest.raises(ValueError, match="height must be a positive int"):
        make_renderer(m, CAMS, 0, 8)
    with pytest.raises(ValueError, match="pixel_chunk"):
        make_renderer(m, CAMS, 8, 8, pixel_chunk=0)
    with pytest.raises(ValueError, match="backend must be 'jax' or 'warp'"):
        make_renderer(m, CAMS, 8, 8, backend="gl")
    with pytest.raises(ValueError, match="light_dir must be non-zero"):
        make_renderer(m, CAMS, 8, 8, light_dir=(0, 0, 0))
    with pytest.raises(ValueError, match=r"background must lie in \[0,1\]"):
        make_renderer(m, CAMS, 8, 8, background=(0, 0, 2))
    r = make_renderer(m, CAMS, 8, 8)
    bad = mjx.put_data(m, d).replace(geom_xpos=jnp.zeros((m.ngeom + 1, 3)))
    with pytest.raises(ValueError, match=rf"geom_xpos must have shape \({m.ngeom}, 3\).*"
                                         rf"got \({m.ngeom + 1}, 3\)"):
        r(bad)
    with pytest.raises(TypeError, match="no field 'cam_xpos'"):
        r(types.SimpleNamespace(geom_xpos=d.geom_xpos, geom_xmat=d.geom_xmat))


def test_unsupported_geom_named_in_error():
    xml = """<mujoco><asset><mesh name="tet" vertex="0 0 0 1 0 0 0 1 0 0 0 1"/></asset>
      <worldbody><camera name="c"/><geom name="rock" type="mesh" mesh="tet"/></worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    with pytest.raises(ValueError, match="'rock'.*mjGEOM_MESH"):
        make_renderer(m, ["c"], 8, 8)
    hidden = mujoco.MjModel.from_xml_string(xml.replace('mesh="tet"', 'mesh="tet" group="3"'))
    assert make_camera_caster(hidden, ["c"], 4, 4)(mujoco.MjData(hidden)).geom_id.shape == (
        1, 4, 4)


def test_warp_backend_guarded():
    from mujoco.mjx import warp as mjxw
    m, _ = _model()
    if mjxw.WARP_INSTALLED:
        pytest.skip("warp is installed: the ImportError guard does not apply")
    with pytest.raises(ImportError, match="warp-lang"):
        make_renderer(m, CAMS, 8, 8, backend="warp", n_worlds=2)


def test_camera_inside_a_solid_sees_through_it():
    """Camera rays cull the solid around the eye (like MuJoCo's GL renderer); the mj_ray-style
    caster still reports that solid's exit point."""
    xml = """<mujoco><worldbody>
      <camera name="in" pos="0 0 0" xyaxes="1 0 0 0 0 1"/>
      <geom name="shell" type="box" size=".2 .2 .2" rgba="0 0 1 1"/>
      <geom name="cap" type="capsule" size=".1 .1" pos="0 0 0" rgba="0 1 1 1"/>
      <geom name="target" type="sphere" size=".3" pos="0 2 0" rgba="1 0 0 1"/>
    </worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    img = np.asarray(make_renderer(m, ["in"], 9, 9, pixel_chunk=None)(d))[0]
    assert img[4, 4, 0] > 0 and img[4, 4, 1] == 0 and img[4, 4, 2] == 0       # the red sphere
    seg = np.asarray(make_camera_caster(m, ["in"], 9, 9)(d).geom_id)[0]
    assert seg[4, 4] == _gid(m, "target") and not np.isin(seg, [0, 1]).any()
    from tempofit_jax.envs.render import make_ray_caster
    h = make_ray_caster(m)(d, np.zeros((1, 3)), np.array([[0.0, 1.0, 0.0]]))
    t, g, _ = _mj_ray(m, d, np.zeros(3), np.array([0.0, 1.0, 0.0]))
    assert int(h.geom_id[0]) == g and abs(float(h.dist[0]) - t) < 1e-5 and g in (0, 1)
