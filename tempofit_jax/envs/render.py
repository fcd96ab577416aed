"""Pure-JAX ray-cast camera renderer for MJX scenes.

`make_renderer(mj_model, cameras, H, W)` returns `render(data) -> uint8 [n_cams, H, W, 3]`: one
primary ray per pixel from the MuJoCo camera pose (camera looks along its local -z, y up,
vertical field of view `cam_fovy`), the nearest hit over all visible geoms by analytic
intersection (plane, sphere, capsule, ellipsoid, cylinder, box), an analytic normal, Lambert +
ambient shading under one fixed directional light and, optionally, one shadow ray per pixel.
`render` is pure: it reads only `geom_xpos [ngeom,3]`, `geom_xmat [ngeom,3,3]` (or MjData's
`[ngeom,9]`), `cam_xpos [ncam,3]`, `cam_xmat [ncam,3,3]` of the data (an `mjx.Data`, a
`mujoco.MjData` or any object with those fields). The returned function is already jitted on
those arrays (it compiles once per input shape; jit / vmap it again freely, e.g.
`jax.vmap(render)` over a batch of episodes). Pixels are processed in chunks of `pixel_chunk`
rays (`lax.map` over whole chunks; the last chunk is padded) to bound memory; a perspective
camera's eye and the light direction are moved into the geom frames once, not per ray.

Everything about the model (geom types, sizes, colours, textures, camera intrinsics) is read
once into NumPy constants; nothing is re-read per call.

`make_ray_caster(mj_model)` exposes the geometry kernel itself: `cast(data, origins [N,3],
dirs [N,3]) -> RayHits(dist [N], geom_id [N], normal [N,3])`, with the semantics of
`mujoco.mj_ray` (nearest hit with x >= 0; planes are hit from their front side only; a ray
starting inside a solid hits its exit point; geoms with alpha 0 or an excluded group are
skipped).

`make_camera_caster(mj_model, cameras, H, W)` casts the renderer's own pixel rays and returns
per-pixel distance, geom id (a segmentation image) and normal, each [n_cams, H, W(, 3)].
Camera rays (renderer and camera caster) cull back faces: a solid that contains the camera is
invisible to it (as in MuJoCo's OpenGL and Warp renderers); shadow rays and make_ray_caster
keep mj_ray's exit hits.

`backend="warp"` delegates to `mujoco.mjx.render` (MuJoCo Warp; needs `warp-lang` and a CUDA
GPU). It cannot be vmapped: the render context is built for a fixed `n_worlds`, and its
`render(batched_data)` returns uint8 `[n_worlds, n_cams, H, W, 3]`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

__all__ = ["RayHits", "make_renderer", "make_ray_caster", "make_camera_caster", "SUPPORTED_GEOMS"]

_PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
_SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
_CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
_ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)
_CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
_BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
SUPPORTED_GEOMS = {_PLANE: "plane", _SPHERE: "sphere", _CAPSULE: "capsule",
                   _ELLIPSOID: "ellipsoid", _CYLINDER: "cylinder", _BOX: "box"}
_TYPE_ORDER = (_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX)
_MISS = jnp.inf
_GEOM_FIELDS = ("geom_xpos", "geom_xmat")
_CAM_FIELDS = ("cam_xpos", "cam_xmat")
_DEFAULT_GEOM_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)


class RayHits(NamedTuple):
    """Result of casting N rays. dist: [N] float32 (inf on a miss); geom_id: [N] int32 model
    geom id (-1 on a miss); normal: [N,3] float32 unit outward world normal of the hit surface
    (as mj_ray reports it; zeros on a miss)."""
    dist: jax.Array
    geom_id: jax.Array
    normal: jax.Array


# ----------------------------------------------------------------------------- static scene
@dataclasses.dataclass(frozen=True)
class _Scene:
    """Static (NumPy) description of the rendered geoms, sorted by type (see _TYPE_ORDER).
    ids [G] model geom ids; types [G]; size [G,3]; rgb [G,3] in [0,1]; texture lookup for
    planes: tex_adr/tex_w/tex_h [G] int (tex_adr -1: untextured), tex_rep [G,2] repeats per
    metre; tex_rgb [Ntexel,3] float32 (all used 2-D textures concatenated); ngeom: model
    ngeom; spans: per type (type, start, stop) into the sorted arrays."""
    ids: np.ndarray
    types: np.ndarray
    size: np.ndarray
    rgb: np.ndarray
    tex_adr: np.ndarray
    tex_w: np.ndarray
    tex_h: np.ndarray
    tex_rep: np.ndarray
    tex_rgb: np.ndarray
    ngeom: int
    spans: tuple[tuple[int, int, int], ...]


def _geom_name(m: mujoco.MjModel, g: int) -> str:
    name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
    return f"geom {g} ({name!r})" if name else f"geom {g}"


def _base_rgba(m: mujoco.MjModel, g: int) -> np.ndarray:
    """MuJoCo's visual colour rule: the material rgba, unless the geom rgba differs from the
    internal default, in which case the geom rgba wins."""
    rgba = np.asarray(m.geom_rgba[g], np.float32)
    mat = int(m.geom_matid[g])
    if mat >= 0 and np.allclose(rgba, _DEFAULT_GEOM_RGBA):
        return np.asarray(m.mat_rgba[mat], np.float32)
    return rgba


def _build_scene(m: mujoco.MjModel, geom_groups: Sequence[int]) -> _Scene:
    groups = set(int(g) for g in geom_groups)
    rows = []  # (type, id, size, rgb, tex_adr, tex_w, tex_h, rep)
    texels: list[np.ndarray] = []
    tex_offset: dict[int, int] = {}
    n_texel = 0
    for g in range(m.ngeom):
        if int(m.geom_group[g]) not in groups:
            continue
        rgba = _base_rgba(m, g)
        if rgba[3] == 0.0 or m.geom_rgba[g][3] == 0.0:
            continue
        t = int(m.geom_type[g])
        if t not in SUPPORTED_GEOMS:
            raise ValueError(
                f"render: {_geom_name(m, g)} has geom type {mujoco.mjtGeom(t).name}, which the "
                f"JAX renderer cannot intersect (supported: {sorted(SUPPORTED_GEOMS.values())}). "
                f"Put it in a geom group outside geom_groups={sorted(groups)} or give it rgba "
                f"alpha 0 to hide it.")
        size = np.asarray(m.geom_size[g], np.float32)
        adr, w, h, rep = -1, 0, 0, np.zeros(2, np.float32)
        mat = int(m.geom_matid[g])
        if t == _PLANE and mat >= 0:
            tex = _material_texture(m, mat)
            if tex >= 0:
                if tex not in tex_offset:
                    tex_offset[tex] = n_texel
                    data = _texture_rgb(m, tex)
                    texels.append(data)
                    n_texel += data.shape[0]
                adr, w, h = tex_offset[tex], int(m.tex_width[tex]), int(m.tex_height[tex])
                rep = np.asarray(m.mat_texrepeat[mat], np.float32)
                if not bool(m.mat_texuniform[mat]):
                    # repeats over the plane's extent (2*size); infinite planes: per metre
                    ext = np.where(size[:2] > 0, 2.0 * size[:2], 1.0)
                    rep = rep / ext
        rows.append((t, g, size, rgba[:3], adr, w, h, rep))
    rows.sort(key=lambda r: (_TYPE_ORDER.index(r[0]), r[1]))
    types = np.array([r[0] for r in rows], np.int32)
    spans = []
    for t in _TYPE_ORDER:
        idx = np.nonzero(types == t)[0]
        if idx.size:
            spans.append((t, int(idx[0]), int(idx[-1]) + 1))
    return _Scene(
        ids=np.array([r[1] for r in rows], np.int32), types=types,
        size=np.array([r[2] for r in rows], np.float32).reshape(-1, 3),
        rgb=np.array([r[3] for r in rows], np.float32).reshape(-1, 3),
        tex_adr=np.array([r[4] for r in rows], np.int32),
        tex_w=np.array([r[5] for r in rows], np.int32),
        tex_h=np.array([r[6] for r in rows], np.int32),
        tex_rep=np.array([r[7] for r in rows], np.float32).reshape(-1, 2),
        tex_rgb=(np.concatenate(texels) if texels else np.ones((1, 3), np.float32)),
        ngeom=int(m.ngeom), spans=tuple(spans))


def _material_texture(m: mujoco.MjModel, mat: int) -> int:
    """Id of the 2-D colour texture of material `mat` (role RGB, else USER), or -1."""
    texids = np.atleast_1d(np.asarray(m.mat_texid[mat]))
    if texids.size > int(mujoco.mjtTextureRole.mjTEXROLE_RGB):
        texids = texids[[int(mujoco.mjtTextureRole.mjTEXROLE_RGB),
                         int(mujoco.mjtTextureRole.mjTEXROLE_USER)]]
    for tex in texids:
        tex = int(tex)
        if tex >= 0 and int(m.tex_type[tex]) == int(mujoco.mjtTexture.mjTEXTURE_2D) \
                and int(m.tex_nchannel[tex]) >= 3:
            return tex
    return -1


def _texture_rgb(m: mujoco.MjModel, tex: int) -> np.ndarray:
    """Texture `tex` as float32 [h*w, 3] in [0,1], row-major."""
    w, h, c = int(m.tex_width[tex]), int(m.tex_height[tex]), int(m.tex_nchannel[tex])
    adr = int(m.tex_adr[tex])
    raw = np.asarray(m.tex_data[adr:adr + w * h * c], np.float32).reshape(h * w, c)
    return raw[:, :3] / 255.0


# ------------------------------------------------------------- ray / primitive intersection
# Each function: one ray (o, d: [3] in the geom frame, d unit) vs one geom (size [3]) ->
# distance t >= 0 of the nearest hit (the exit point when o is inside), or inf.

def _first_nonneg(ok: jax.Array, t0: jax.Array, t1: jax.Array) -> jax.Array:
    """Smallest non-negative of (t0 <= t1) where ok, else inf."""
    t = jnp.where(t0 >= 0, t0, jnp.where(t1 >= 0, t1, _MISS))
    return jnp.where(ok, t, _MISS)


def _t_plane(o, d, size):
    front = d[2] < -1e-10                                    # front face only (as mj_ray)
    t = -o[2] / jnp.where(front, d[2], -1.0)
    x, y = o[0] + t * d[0], o[1] + t * d[1]
    inside = (((size[0] <= 0) | (jnp.abs(x) <= size[0]))
              & ((size[1] <= 0) | (jnp.abs(y) <= size[1])))
    return jnp.where(front & (t >= 0) & inside, t, _MISS)


def _sphere_roots(o, d, r):
    """Roots of |o + t d| = r for unit d, in the cancellation-free form (closest approach)."""
    b = jnp.dot(o, d)
    perp = o - b * d
    det = r * r - jnp.dot(perp, perp)
    s = jnp.sqrt(jnp.maximum(det, 0.0))
    return det >= 0, -b - s, -b + s


def _t_sphere(o, d, size):
    ok, t0, t1 = _sphere_roots(o, d, size[0])
    return _first_nonneg(ok, t0, t1)


def _t_ellipsoid(o, d, size):
    os_, ds = o / size, d / size                             # unit sphere in scaled frame
    a = jnp.dot(ds, ds)
    b = jnp.dot(os_, ds) / a
    perp = os_ - b * ds
    det = (1.0 - jnp.dot(perp, perp)) / a
    s = jnp.sqrt(jnp.maximum(det, 0.0))
    return _first_nonneg(det >= 0, -b - s, -b + s)


def _side_roots(o, d, r):
    """Roots of x^2 + y^2 = r^2 along the ray (infinite cylinder about z)."""
    a = d[0] * d[0] + d[1] * d[1]
    a_safe = jnp.where(a > 1e-12, a, 1.0)
    b = (o[0] * d[0] + o[1] * d[1]) / a_safe
    px, py = o[0] - b * d[0], o[1] - b * d[1]
    det = (r * r - (px * px + py * py)) / a_safe
    s = jnp.sqrt(jnp.maximum(det, 0.0))
    return (a > 1e-12) & (det >= 0), -b - s, -b + s


def _nonneg(ok, t):
    return jnp.where(ok & (t >= 0), t, _MISS)


def _t_cylinder(o, d, size):
    r, h = size[0], size[1]
    ok, t0, t1 = _side_roots(o, d, r)
    cand = [_nonneg(ok & (jnp.abs(o[2] + t * d[2]) <= h), t) for t in (t0, t1)]
    dz_ok = jnp.abs(d[2]) > 1e-12
    dz = jnp.where(dz_ok, d[2], 1.0)
    for zc in (-h, h):
        t = (zc - o[2]) / dz
        x, y = o[0] + t * d[0], o[1] + t * d[1]
        cand.append(_nonneg(dz_ok & (x * x + y * y <= r * r), t))
    return jnp.min(jnp.stack(cand))


def _t_capsule(o, d, size):
    r, h = size[0], size[1]
    ok, t0, t1 = _side_roots(o, d, r)
    cand = [_nonneg(ok & (jnp.abs(o[2] + t * d[2]) <= h), t) for t in (t0, t1)]
    for zc in (-h, h):                      # hemispherical caps: only their outer half counts
        sok, s0, s1 = _sphere_roots(o - jnp.array([0.0, 0.0, 1.0]) * zc, d, r)
        cand += [_nonneg(sok & ((o[2] + t * d[2]) * jnp.sign(zc) >= h), t) for t in (s0, s1)]
    return jnp.min(jnp.stack(cand))


def _t_box(o, d, size):
    # slab method; a (near-)parallel axis gets |1/d| = 1e12: its slab interval is then
    # +-huge around 0 when the origin lies inside the slab, and entirely out of reach otherwise
    inv = 1.0 / jnp.where(jnp.abs(d) < 1e-12, 1e-12, d)
    mid, half = -o * inv, jnp.abs(size * inv)
    tnear, tfar = jnp.max(mid - half), jnp.min(mid + half)
    return _first_nonneg(tnear <= tfar, tnear, tfar)


_T_FN = {_PLANE: _t_plane, _SPHERE: _t_sphere, _CAPSULE: _t_capsule,
         _ELLIPSOID: _t_ellipsoid, _CYLINDER: _t_cylinder, _BOX: _t_box}


def _inside(t: int, q: jax.Array, size: jax.Array) -> jax.Array:
    """Whether local point q [3] lies strictly inside a solid of static type t. Planes: never
    (they are one-sided already). Excluding solids that contain the ray origin is backface
    culling for convex primitives: what a camera (and MuJoCo's OpenGL / Warp renderers) shows."""
    r, h = size[0], size[1]
    if t == _SPHERE:
        return jnp.dot(q, q) < r * r
    if t == _ELLIPSOID:
        qs = q / size
        return jnp.dot(qs, qs) < 1.0
    if t == _BOX:
        return jnp.all(jnp.abs(q) < size)
    if t == _CYLINDER:
        return (q[0] * q[0] + q[1] * q[1] < r * r) & (jnp.abs(q[2]) < h)
    if t == _CAPSULE:
        a = q - jnp.array([0.0, 0.0, 1.0]) * jnp.clip(q[2], -h, h)
        return jnp.dot(a, a) < r * r
    return jnp.asarray(False)


def _local_normal(t: jax.Array, q: jax.Array, size: jax.Array) -> jax.Array:
    """Outward normal [3] at local surface point q of a geom of type t (traced int)."""
    r, h = size[0], size[1]
    ez = jnp.array([0.0, 0.0, 1.0])
    sphere_n = q
    ell_n = q / (size * size)
    cap_n = q - ez * jnp.clip(q[2], -h, h)
    rho = jnp.sqrt(q[0] * q[0] + q[1] * q[1])
    on_cap = jnp.abs(jnp.abs(q[2]) - h) < jnp.abs(rho - r)
    cyl_n = jnp.where(on_cap, ez * jnp.sign(q[2]), jnp.array([q[0], q[1], 0.0]))
    ax = jnp.argmax(jnp.abs(q) / size)
    box_n = jax.nn.one_hot(ax, 3) * jnp.sign(q[ax])
    n = jnp.select([t == _PLANE, t == _SPHERE, t == _CAPSULE, t == _ELLIPSOID, t == _CYLINDER],
                   [ez, sphere_n, cap_n, ell_n, cyl_n], box_n)
    return n / jnp.maximum(jnp.linalg.norm(n), 1e-12)


# ------------------------------------------------------------------------ scene-level casts
class _Poses(NamedTuple):
    pos: jax.Array   # [G,3] world positions of the rendered geoms
    mat: jax.Array   # [G,3,3] world rotations (local -> world)


def _poses(scene: _Scene, data) -> _Poses:
    xpos = _field(data, "geom_xpos", (scene.ngeom, 3))
    xmat = _field(data, "geom_xmat", (scene.ngeom, 3, 3), alt=(scene.ngeom, 9))
    ids = jnp.asarray(scene.ids)
    return _Poses(xpos[ids], xmat.reshape(scene.ngeom, 3, 3)[ids])


def _jit_on_fields(core: Callable, names: Sequence[str]) -> Callable:
    """jit `core(fields, *args)` and call it with {name: data.name}: the data object itself
    (mjx.Data, mujoco.MjData, any namespace) never enters jit, only the pose arrays do."""
    jcore = jax.jit(lambda fields, *args: core(types.SimpleNamespace(**fields), *args))

    def call(data, *args):
        for n in names:
            if not hasattr(data, n):
                raise TypeError(f"render: data has no field {n!r}; pass an mjx.Data (or an "
                                f"object with {', '.join(names)})")
        return jcore({n: jnp.asarray(getattr(data, n)) for n in names}, *args)

    return call


def _field(data, name: str, shape: tuple, alt: tuple | None = None) -> jax.Array:
    if not hasattr(data, name):
        raise TypeError(f"render: data has no field {name!r}; pass an mjx.Data "
                        f"(or an object with geom_xpos/geom_xmat/cam_xpos/cam_xmat)")
    x = jnp.asarray(getattr(data, name))
    if x.shape != shape and x.shape != alt:
        want = f"{shape}" + (f" or {alt}" if alt else "")
        raise ValueError(f"render: data.{name} must have shape {want} (unbatched; vmap the "
                         f"renderer for a batch), got {x.shape}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"render: data.{name} must be floating point, got {x.dtype}")
    return x.astype(jnp.float32)


def _to_local_points(poses: _Poses, o: jax.Array) -> jax.Array:
    """World point o [3] in every geom frame: R^T (o - p), [G,3]."""
    return jnp.einsum("gji,gj->gi", poses.mat, o[None, :] - poses.pos)


def _to_local_dirs(poses: _Poses, d: jax.Array) -> jax.Array:
    """World direction d [3] in every geom frame: R^T d, [G,3]."""
    return jnp.einsum("gji,j->gi", poses.mat, d)


def _nearest(scene: _Scene, poses: _Poses, o: jax.Array, d: jax.Array, *,
             lo: jax.Array | None = None, ld: jax.Array | None = None, cull: bool = False):
    """One world ray (o, d [3], d unit) vs all geoms -> (t scalar, index into scene or -1).
    lo / ld: the ray origin / direction already in the geom frames ([G,3]) when they are
    shared by many rays (a perspective camera's eye, the light direction): computed once.
    cull: ignore solids that contain the origin (camera rays); else mj_ray's exit hits."""
    if scene.ids.size == 0:
        return jnp.asarray(_MISS, jnp.float32), jnp.asarray(-1, jnp.int32)
    lo = _to_local_points(poses, o) if lo is None else lo
    ld = _to_local_dirs(poses, d) if ld is None else ld
    size = jnp.asarray(scene.size)
    ts = [jax.vmap(_T_FN[t])(lo[a:b], ld[a:b], size[a:b]) for t, a, b in scene.spans]
    if cull:
        ts = [jnp.where(jax.vmap(functools.partial(_inside, t))(lo[a:b], size[a:b]), _MISS,
                        tt) for tt, (t, a, b) in zip(ts, scene.spans)]
    ts = jnp.concatenate(ts)
    k = jnp.argmin(ts)
    tk = ts[k]
    return tk, jnp.where(jnp.isfinite(tk), k, -1).astype(jnp.int32)


def _hit_normal(scene: _Scene, poses: _Poses, o, d, t, k, *, face_ray: bool):
    """World unit normal [3] at the hit of ray (o,d) on scene geom k: outward, or flipped to
    face the ray origin when face_ray (what shading needs for rays from inside a solid)."""
    if scene.ids.size == 0:                                  # nothing visible: all misses
        return jnp.zeros(3, jnp.float32)
    kk = jnp.maximum(k, 0)
    rot = poses.mat[kk]
    p = o + jnp.where(k >= 0, t, 0.0) * d
    q = rot.T @ (p - poses.pos[kk])
    n = rot @ _local_normal(jnp.asarray(scene.types)[kk], q, jnp.asarray(scene.size)[kk])
    if face_ray:
        n = jnp.where(jnp.dot(n, d) > 0, -n, n)
    return jnp.where(k >= 0, n, 0.0)


def _map_rays(fn: Callable, xs, chunk: int | None):
    """Apply a per-ray fn over leading axis N, in chunks of `chunk` rays (None: all at once).

    N is padded (edge rays repeated, results dropped) to whole chunks, so there is exactly one
    compiled loop body and no remainder copy."""
    n = jax.tree.leaves(xs)[0].shape[0]
    if chunk is None or chunk >= n:
        return jax.vmap(fn)(*xs)
    n_chunks = -(-n // chunk)
    pad = n_chunks * chunk - n
    xs = jax.tree.map(lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad, 0)])
                      .reshape((n_chunks, chunk) + a.shape[1:]), xs)
    out = jax.lax.map(lambda x: jax.vmap(fn)(*x), xs)
    return jax.tree.map(lambda a: a.reshape((n_chunks * chunk,) + a.shape[2:])[:n], out)


def make_ray_caster(mj_model: mujoco.MjModel, *, geom_groups: Sequence[int] = (0, 1, 2),
                    ray_chunk: int | None = None):
    """Returns cast(data, origins [N,3], dirs [N,3]) -> RayHits (see module docstring).

    `dirs` need not be unit: distances are returned in units of |dir| as mj_ray does."""
    scene = _build_scene(mj_model, geom_groups)
    ids = jnp.asarray(np.append(scene.ids, -1).astype(np.int32))

    def cast(data, origins, dirs) -> RayHits:
        origins = _check_rays("origins", origins)
        dirs = _check_rays("dirs", dirs)
        if origins.shape != dirs.shape:
            raise ValueError(f"cast: origins {origins.shape} and dirs {dirs.shape} differ")
        poses = _poses(scene, data)
        norm = jnp.linalg.norm(dirs, axis=-1, keepdims=True)
        unit = dirs / jnp.maximum(norm, 1e-30)

        def one(o, d):
            t, k = _nearest(scene, poses, o, d)
            return t, k, _hit_normal(scene, poses, o, d, t, k, face_ray=False)

        t, k, n = _map_rays(one, (origins, unit), ray_chunk)
        return RayHits(t / norm[:, 0], ids[k], n)

    return _jit_on_fields(cast, _GEOM_FIELDS)


def _check_rays(name, x):
    x = jnp.asarray(x)
    if x.ndim != 2 or x.shape[-1] != 3:
        raise ValueError(f"cast: {name} must have shape [N,3], got {x.shape}")
    return x.astype(jnp.float32)


# ------------------------------------------------------------------------------- cameras
def _camera_rays(m: mujoco.MjModel, cam: int, height: int, width: int):
    """Camera-frame ray offsets and unit directions, each float32 [H*W,3], row-major pixels
    (row 0 = image top). Perspective: origin offset 0, dir ~ (x, y, -1); orthographic (fovy
    is the vertical extent in metres): offset (x, y, 0), dir (0, 0, -1)."""
    jj, ii = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    u = (2.0 * jj / width - 1.0) * (width / height)          # [-aspect, aspect]
    v = 1.0 - 2.0 * ii / height                               # [1, -1], top row first
    fovy = float(m.cam_fovy[cam])
    if int(m.cam_projection[cam]) == int(mujoco.mjtProjection.mjPROJ_ORTHOGRAPHIC):
        half = 0.5 * fovy
        off = np.stack([u * half, v * half, np.zeros_like(u)], -1)
        dirs = np.broadcast_to(np.array([0.0, 0.0, -1.0]), off.shape)
    else:
        th = math.tan(math.radians(fovy) / 2.0)
        dirs = np.stack([u * th, v * th, -np.ones_like(u)], -1)
        dirs = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)
        off = np.zeros_like(dirs)
    return (off.reshape(-1, 3).astype(np.float32), dirs.reshape(-1, 3).astype(np.float32))


def _camera_rig(m: mujoco.MjModel, cam_ids: Sequence[int], height: int, width: int):
    """Returns world_rays(data) -> (origins, dirs), each float32 [n_cams, H*W, 3] (row-major
    pixels), from data.cam_xpos [ncam,3] / cam_xmat [ncam,3,3]; and a static tuple telling
    per camera whether all its rays share one origin (perspective)."""
    rays = [_camera_rays(m, c, height, width) for c in cam_ids]
    off = jnp.asarray(np.stack([r[0] for r in rays]))           # [C, HW, 3]
    ldir = jnp.asarray(np.stack([r[1] for r in rays]))          # [C, HW, 3]
    idx = jnp.asarray(np.array(cam_ids, np.int32))
    ncam = int(m.ncam)

    def world_rays(data):
        cpos = _field(data, "cam_xpos", (ncam, 3))[idx]
        cmat = _field(data, "cam_xmat", (ncam, 3, 3), alt=(ncam, 9)).reshape(ncam, 3, 3)[idx]
        origins = cpos[:, None, :] + jnp.einsum("cij,cnj->cni", cmat, off)
        dirs = jnp.einsum("cij,cnj->cni", cmat, ldir)
        return origins, dirs

    perspective = tuple(int(m.cam_projection[c]) != int(mujoco.mjtProjection.mjPROJ_ORTHOGRAPHIC)
                        for c in cam_ids)
    return world_rays, perspective


def _per_camera(poses: _Poses, origins, dirs, perspective, fn, chunk):
    """Run fn(o, d, lo) over each camera's rays ([C, HW, 3] each) -> outputs with a leading
    camera axis. lo: the eye in the geom frames for a perspective camera (shared by all its
    rays, computed once), else None. Cameras of one projection share one compiled body
    (lax.map over cameras)."""
    persp = np.asarray(perspective, bool)
    parts, order = [], []
    for flag in (True, False):
        idx = np.nonzero(persp == flag)[0]
        if idx.size == 0:
            continue

        def one_cam(od, flag=flag):
            o, d = od
            lo = _to_local_points(poses, o[0]) if flag else None
            return _map_rays(lambda oo, dd: fn(oo, dd, lo), (o, d), chunk)

        parts.append(jax.lax.map(one_cam, (origins[idx], dirs[idx])))
        order += idx.tolist()
    out = jax.tree.map(lambda *x: jnp.concatenate(x), *parts)
    inv = np.argsort(np.asarray(order))
    return out if np.array_equal(inv, np.arange(len(inv))) else jax.tree.map(
        lambda a: a[inv], out)


def make_camera_caster(mj_model: mujoco.MjModel, cameras: Sequence[str], height: int,
                       width: int, *, geom_groups: Sequence[int] = (0, 1, 2),
                       pixel_chunk: int | None = 4096):
    """Returns cast(data) -> RayHits with fields [n_cams, H, W] (normal [n_cams, H, W, 3]):
    per pixel the distance along the (unit) pixel ray, the model geom id (-1: background; a
    segmentation image) and the outward normal. Same rays and geoms as make_renderer."""
    _check_image_args(height, width, pixel_chunk)
    cam_ids = _camera_ids(mj_model, cameras)
    scene = _build_scene(mj_model, geom_groups)
    world_rays, perspective = _camera_rig(mj_model, cam_ids, height, width)
    ids = jnp.asarray(np.append(scene.ids, -1).astype(np.int32))
    shape = (len(cam_ids), height, width)

    def cast(data) -> RayHits:
        poses = _poses(scene, data)

        def one(o, d, lo):
            t, k = _nearest(scene, poses, o, d, lo=lo, cull=True)
            return t, k, _hit_normal(scene, poses, o, d, t, k, face_ray=False)

        origins, dirs = world_rays(data)
        t, k, n = _per_camera(poses, origins, dirs, perspective, one, pixel_chunk)
        return RayHits(t.reshape(shape), ids[k].reshape(shape), n.reshape(shape + (3,)))

    return _jit_on_fields(cast, _GEOM_FIELDS + _CAM_FIELDS)


def _check_image_args(height, width, pixel_chunk):
    for name, v in (("height", height), ("width", width)):
        if not isinstance(v, (int, np.integer)) or v <= 0:
            raise ValueError(f"make_renderer: {name} must be a positive int, got {v!r}")
    if pixel_chunk is not None and (not isinstance(pixel_chunk, (int, np.integer))
                                    or pixel_chunk <= 0):
        raise ValueError(f"make_renderer: pixel_chunk must be a positive int or None, "
                         f"got {pixel_chunk!r}")


def _camera_ids(m: mujoco.MjModel, cameras: Sequence[str | int]) -> list[int]:
    if isinstance(cameras, (str, int)) or len(cameras) == 0:
        raise ValueError(f"make_renderer: cameras must be a non-empty sequence of camera "
                         f"names, got {cameras!r}")
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in range(m.ncam)]
    ids = []
    for c in cameras:
        cid = (int(c) if isinstance(c, (int, np.integer)) and 0 <= int(c) < m.ncam
               else mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, str(c)))
        if cid < 0:
            raise ValueError(f"make_renderer: unknown camera {c!r}; the model has {names}")
        if np.any(np.asarray(m.cam_sensorsize[cid]) > 0):
            raise ValueError(f"make_renderer: camera {c!r} uses sensorsize/focal intrinsics, "
                             f"which this renderer does not model; use fovy instead")
        ids.append(int(cid))
    return ids


def _vec3(name: str, x, *, unit_range: bool = False) -> np.ndarray:
    a = np.asarray(x, np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"make_renderer: {name} must be 3 finite floats, got {x!r}")
    if unit_range and (a.min() < 0 or a.max() > 1):
        raise ValueError(f"make_renderer: {name} must lie in [0,1], got {x!r}")
    return a


# ------------------------------------------------------------------------------ renderer
def make_renderer(mj_model: mujoco.MjModel, cameras: Sequence[str], height: int, width: int,
                  *, shadows: bool = False, backend: str = "jax",
                  pixel_chunk: int | None = 4096,
                  light_dir=(0.3, 0.2, -1.0), background=(0.35, 0.4, 0.45),
                  ambient: float = 0.35, diffuse: float = 0.65,
                  shadow_bias: float = 1e-3, shadow_strength: float = 1.0,
                  geom_groups: Sequence[int] = (0, 1, 2), n_worlds: int | None = None):
    """Build `render(data) -> uint8 [n_cams, H, W, 3]` for the named cameras.

    light_dir: direction the (directional) light travels, world frame; background: RGB in
    [0,1] of pixels that hit nothing; colour = rgb * (ambient + diffuse * max(0, n.l) * lit),
    lit = 1 - shadow_strength where a shadow ray toward the light is blocked (shadows=True).
    pixel_chunk: rays per `lax.map` step (None: all n_cams*H*W rays at once).
    geom_groups: geom groups that are drawn (MuJoCo's default visible groups 0,1,2).
    Geom colour follows MuJoCo: material rgba unless the geom rgba is set; a 2-D texture on a
    plane's material (e.g. a builtin checker) is sampled nearest-texel with its texrepeat.
    Transparency (0 < alpha < 1) is drawn opaque.
    backend="warp": see module docstring; n_worlds (required there) is the batch size.
    """
    _check_image_args(height, width, pixel_chunk)
    cam_ids = _camera_ids(mj_model, cameras)
    if backend == "warp":
        return _make_warp_renderer(mj_model, cam_ids, int(height), int(width), shadows,
                                   background, geom_groups, n_worlds)
    if backend != "jax":
        raise ValueError(f"make_renderer: backend must be 'jax' or 'warp', got {backend!r}")
    light = _vec3("light_dir", light_dir)
    if np.linalg.norm(light) < 1e-9:
        raise ValueError("make_renderer: light_dir must be non-zero")
    to_light = jnp.asarray(-light / np.linalg.norm(light), jnp.float32)
    bg = jnp.asarray(_vec3("background", background, unit_range=True), jnp.float32)
    scene = _build_scene(mj_model, geom_groups)
    world_rays, perspective = _camera_rig(mj_model, cam_ids, height, width)
    n_cams = len(cam_ids)
    rgb = jnp.asarray(scene.rgb)
    tex_rgb = jnp.asarray(scene.tex_rgb)
    tex = tuple(jnp.asarray(a) for a in (scene.tex_adr, scene.tex_w, scene.tex_h,
                                         scene.tex_rep))

    def base_colour(poses, p, k):
        if scene.ids.size == 0:
            return jnp.zeros(3, jnp.float32)
        kk = jnp.maximum(k, 0)
        adr, w, h, rep = (a[kk] for a in tex)
        q = poses.mat[kk].T @ (p - poses.pos[kk])
        uv = q[:2] * rep
        col = jnp.floor((uv[0] - jnp.floor(uv[0])) * w).astype(jnp.int32)
        row = jnp.floor((uv[1] - jnp.floor(uv[1])) * h).astype(jnp.int32)
        texel = jnp.clip(row, 0, h - 1) * w + jnp.clip(col, 0, w - 1)
        tcol = tex_rgb[jnp.clip(adr + texel, 0, tex_rgb.shape[0] - 1)]
        return rgb[kk] * jnp.where(adr >= 0, tcol, 1.0)

    def render(data) -> jax.Array:
        poses = _poses(scene, data)
        origins, dirs = world_rays(data)
        light_local = _to_local_dirs(poses, to_light) if shadows else None

        def shade(o, d, lo):
            t, k = _nearest(scene, poses, o, d, lo=lo, cull=True)
            n = _hit_normal(scene, poses, o, d, t, k, face_ray=True)
            p = o + jnp.where(k >= 0, t, 0.0) * d
            lam = jnp.maximum(jnp.dot(n, to_light), 0.0)
            if shadows:
                ts, _ = _nearest(scene, poses, p + shadow_bias * n, to_light, ld=light_local)
                lam = lam * jnp.where(jnp.isfinite(ts), 1.0 - shadow_strength, 1.0)
            c = base_colour(poses, p, k) * (ambient + diffuse * lam)
            return jnp.where(k >= 0, c, bg)

        col = _per_camera(poses, origins, dirs, perspective, shade, pixel_chunk)
        img = jnp.round(jnp.clip(col, 0.0, 1.0) * 255.0).astype(jnp.uint8)
        return img.reshape(n_cams, height, width, 3)

    return _jit_on_fields(render, _GEOM_FIELDS + _CAM_FIELDS)


# --------------------------------------------------------------------------- warp backend
def _make_warp_renderer(m, cam_ids, height, width, shadows, background, geom_groups,
                        n_worlds):
    """MuJoCo Warp path: render(batched warp mjx.Data) -> uint8 [n_worlds, n_cams, H, W, 3].
    The data must come from `mjx.put_model(m, impl='warp')` / `mjx.make_data(..., impl='warp')`
    and carry n_worlds worlds on its leading axis."""
    from mujoco.mjx import warp as mjxw  # part of mujoco-mjx; tells whether warp imports
    if not mjxw.WARP_INSTALLED:
        raise ImportError("make_renderer(backend='warp') needs the `warp-lang` package and a "
                          "CUDA GPU (MuJoCo Warp); warp is not importable here. Use "
                          "backend='jax' or `pip install warp-lang`.")
    if not isinstance(n_worlds, (int, np.integer)) or n_worlds <= 0:
        raise ValueError(f"make_renderer(backend='warp'): n_worlds must be the positive batch "
                         f"size of the data (Warp fixes it in the render context), got "
                         f"{n_worlds!r}")
    from mujoco import mjx
    bg = tuple(float(x) for x in _vec3("background", background, unit_range=True)) + (1.0,)
    mx = mjx.put_model(m, impl="warp")
    ctx = mjx.create_render_context(
        mjm=m, nworld=int(n_worlds), cam_res=(width, height), render_rgb=True,
        render_depth=False, use_shadows=bool(shadows),
        enabled_geom_groups=[int(g) for g in geom_groups], background_color=bg)
    handle = ctx.pytree()

    def render(data) -> jax.Array:
        data = mjx.refit_bvh(mx, data, handle)
        packed, _, _ = mjx.render(mx, data, handle)
        imgs = [mjx.get_rgb(handle, c, packed) for c in cam_ids]  # each [nw, H, W, 3] float
        img = jnp.stack(imgs, axis=1)
        return jnp.round(jnp.clip(img, 0.0, 1.0) * 255.0).astype(jnp.uint8)

    return render


def no_renderer(mj_model: mujoco.MjModel, cameras: Sequence[str], height: int, width: int, **_):
    """A ``renderer_factory`` for physics-only runs (the scripted expert reads privileged state):
    every camera shows one black pixel, uint8 [n_cams, 1, 1, 3], whatever ``height``/``width``."""
    n = len(cameras)
    return lambda data: jnp.zeros((n, 1, 1, 3), jnp.uint8)
