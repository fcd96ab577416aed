"""Env construction, config validation, scene contact plan and input checks (no physics
compile: everything here is host-side or traced once)."""

import itertools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from tempofit_jax.envs import TASK_NAMES, EnvConfig, make_env
from tempofit_jax.envs import scene as S
from tempofit_jax.envs.tasks import TASKS, buttons


def _model(task):
    return mujoco.MjModel.from_xml_string(TASKS[task]().build_scene(EnvConfig(task=task)).xml())


@pytest.mark.parametrize("field,value,msg", [
    ("task", "nope", "EnvConfig.task"),
    ("image_size", 4, "EnvConfig.image_size"),
    ("max_delta", 0.5, "EnvConfig.max_delta"),
    ("substeps", 0, "substeps"),
    ("max_steps", 0, "EnvConfig.max_steps"),
    ("n_distractors", 9, "EnvConfig.n_distractors"),
    ("supersample", 0, "EnvConfig.supersample"),
    ("supersample", 5, "EnvConfig.supersample"),
])
def test_config_rejects_bad_fields(field, value, msg):
    with pytest.raises(ValueError, match=msg):
        EnvConfig(**{field: value})


@pytest.mark.parametrize("task", TASK_NAMES)
def test_every_geom_has_rgba_and_supported_type(task):
    m = _model(task)
    allowed = {int(mujoco.mjtGeom.mjGEOM_PLANE), int(mujoco.mjtGeom.mjGEOM_BOX),
               int(mujoco.mjtGeom.mjGEOM_CYLINDER), int(mujoco.mjtGeom.mjGEOM_SPHERE)}
    assert set(m.geom_type.tolist()) <= allowed
    assert np.all(m.geom_rgba[:, 3] == 1.0)  # explicit, opaque colours everywhere
    # the default grey (0.5 0.5 0.5) would mean a geom without an explicit rgba
    assert not np.any(np.all(np.isclose(m.geom_rgba[:, :3], 0.5), axis=1))


def _collision_pairs(m):
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) for i in range(m.ngeom)]
    pairs = []
    for i, j in itertools.combinations(range(m.ngeom), 2):
        if m.geom_bodyid[i] == m.geom_bodyid[j]:
            continue
        if (m.geom_contype[i] & m.geom_conaffinity[j]) or (m.geom_contype[j] & m.geom_conaffinity[i]):
            pairs.append((names[i], names[j]))
    return pairs


@pytest.mark.parametrize("task", TASK_NAMES)
def test_contact_plan_only_fingers_and_drawer_walls(task):
    """Only finger-graspable and cube-drawer-wall pairs may ever collide (the cost plan)."""
    m = _model(task)
    pairs = _collision_pairs(m)
    # button_sequence has nothing to grasp; every other task must have something
    assert bool(pairs) == (task != "button_sequence"), pairs
    for a, b in pairs:
        kinds = {a.split("_")[0], b.split("_")[0]}
        finger = any(n.startswith("finger") for n in (a, b))
        wall = any(n.startswith("drawer") and not n.endswith("handle") for n in (a, b))
        assert finger or wall, (a, b)
        if wall:
            assert task == "two_drawers" and any(n == "cube" for n in (a, b)), (a, b)
        assert "table" not in kinds


def test_hand_lowest_point_keeps_fingertips_above_table():
    m = _model("return_to_pad")
    d = mujoco.MjData(m)
    jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "hand_z")
    d.qpos[m.jnt_qposadr[jid]] = S.HAND_LOW[2]
    mujoco.mj_forward(m, d)
    for f in ("finger_l", "finger_r"):
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f)
        bottom = d.geom_xpos[g][2] - m.geom_size[g][2]
        assert bottom == pytest.approx(S.HAND_LOW[2] - S.FINGERTIP_BELOW_HAND, abs=1e-6)
        assert 0.0 < bottom < S.BUTTON_PRESS_FINGERTIP_Z


def test_button_instructions_match_orders():
    texts = buttons.ButtonSequence().instructions(EnvConfig(task="button_sequence"))
    assert len(set(texts)) == 6
    for order, text in zip(buttons.ORDERS, texts):
        words = [w for w in text.split() if w in buttons.COLORS]
        assert words == [buttons.COLORS[i] for i in order]


def _const_renderer(m, cams, h, w, **kw):  # only for the input-validation tests below
    return lambda d: jnp.zeros((len(cams), h, w, 3), jnp.uint8)


def test_step_rejects_bad_action_shape_and_dtype():
    env = make_env(EnvConfig(task="stove_toggle"), renderer_factory=_const_renderer)
    state = None  # the check fires before the state is touched
    with pytest.raises(ValueError, match=r"action must have shape \(4,\).*got shape \(3,\)"):
        env.step(state, jnp.zeros(3))
    with pytest.raises(ValueError, match=r"got shape \(2, 4\)"):
        env.step(state, jnp.zeros((2, 4)))
    with pytest.raises(ValueError, match="floating point"):
        env.step(state, jnp.zeros(4, jnp.int32))


def test_tokenizer_output_is_validated():
    bad = lambda text: (np.zeros(5, np.int32), np.ones(5, bool))
    with pytest.raises(ValueError, match=r"expected tokens and mask of shape \(32,\).*got \(5,\)"):
        make_env(EnvConfig(task="button_sequence"), tokenizer=bad, renderer_factory=_const_renderer)


def test_tokens_are_a_table_of_the_instructions():
    def tok(text):
        ids = np.array([len(w) for w in text.split()][:32], np.int32)
        out = np.zeros(32, np.int32)
        out[:len(ids)] = ids
        return out, np.arange(32) < len(ids)

    env = make_env(EnvConfig(task="button_sequence"), tokenizer=tok, renderer_factory=_const_renderer)
    reset = jax.jit(jax.vmap(env.reset))
    st = reset(jax.random.split(jax.random.key(3), 8))
    for b in range(8):
        text = env.instructions[int(st.obs["instruction"][b])]
        want_t, want_m = tok(text)
        np.testing.assert_array_equal(st.obs["tokens"][b], want_t)
        np.testing.assert_array_equal(st.obs["token_mask"][b], want_m)
        # the instruction agrees with the privileged order of this episode
        order = [buttons.COLORS[i] for i in np.asarray(st.info["order"][b])]
        assert [w for w in text.split() if w in buttons.COLORS] == order
    assert "tokens" not in make_env(EnvConfig(task="button_sequence"),
                                    renderer_factory=_const_renderer).reset(jax.random.key(0)).obs


def test_supersampled_render_is_the_block_mean_of_the_finer_render():
    """supersample=2 at 16 px: exactly the 2 x 2 block means (float64 NumPy, rounded) of the same
    scene rendered at 32 px with one ray per pixel; edges get in-between shades (more distinct
    colours than the one-ray 16 px image has)."""
    from tempofit_jax.envs.core import box_downsample

    key = jax.random.key(4)
    cfg = dict(task="two_in_bin_open")
    fine = jax.jit(make_env(EnvConfig(image_size=32, **cfg)).reset)(key).obs["images"]
    ss = jax.jit(make_env(EnvConfig(image_size=16, supersample=2, **cfg)).reset)(key).obs["images"]
    one = jax.jit(make_env(EnvConfig(image_size=16, **cfg)).reset)(key).obs["images"]
    for cam in ("base", "wrist"):
        f = np.asarray(fine[cam], np.float64)
        want = np.round(f.reshape(16, 2, 16, 2, 3).mean(axis=(1, 3))).astype(np.uint8)
        got = np.asarray(ss[cam])
        assert got.shape == (16, 16, 3) and got.dtype == np.uint8
        np.testing.assert_array_equal(got, want)
    colours = lambda im: len(np.unique(np.asarray(im).reshape(-1, 3), axis=0))
    assert colours(ss["base"]) > colours(one["base"])
    with pytest.raises(ValueError, match="not a multiple"):
        box_downsample(jnp.zeros((5, 4, 3), jnp.uint8), 2)
