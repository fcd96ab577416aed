"""Per task (one compile each, module-scoped): the scripted expert succeeds, the observation
contract holds, finished episodes freeze, and the task's ambiguity is real: two reachable states
that need different expert actions render to (nearly) identical images with the real renderer.

Position jitter is 0 here so that episodes differing only in the hidden variable can be
compared pixel for pixel; ``scripts/bench_envs.py --expert-success`` measures the expert with
the default jitter over 256 episodes.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tempofit_jax.envs import CAMERAS, TASK_NAMES, EnvConfig, make_env
from tempofit_jax.envs import scene as S
from tempofit_jax.envs.expert import expert_state, make_expert
from tempofit_jax.envs.rollout import make_rollout
from tempofit_jax.envs.tasks import bin as binmod
from tempofit_jax.envs.tasks import drawers, pads

from expert_common import replay_expert_plan

B = 8
RES = 32
SAME = 1.5  # mean |diff| (0-255) below which two images count as the same view
DIFFERENT = 4.0

TASKS = [t for t in TASK_NAMES if t != "two_in_bin_open"]

# Control steps recorded per task: the longest of the B expert episodes (79-85, 88-91, 191-208,
# 162-174, 207-214, 121-144 steps here) plus at least 10 steps (two policy calls) of finished,
# frozen episode, rounded up to whole calls of 5 steps. The tasks' own limits (130, 140, 260,
# 190, 300, 170) would record 20-85 more frozen steps per episode. An episode that needed more
# than its budget (but no more than ``env.max_steps``) fails ``test_expert_succeeds``: raise it.
BUDGET = {"stove_toggle": 95, "button_sequence": 105, "cup_shell_game": 220, "return_to_pad": 185,
          "two_drawers": 225, "two_in_bin": 155}


def _distinct_scenes(env, keys):
    """The reset keys of ``keys`` [B] that sample different scenes: (the first row of each scene,
    and for every row the index of its scene among those). With position jitter 0 many of the B
    keys draw the same scene (the same slots, pads, drawer); the env and the expert are
    deterministic and each episode of a batch runs on its own, so rows with the same sampled
    scene (bit for bit: qpos and every info leaf) play the same episode."""
    qpos0 = jnp.asarray(env.mj_model.qpos0, jnp.float32)
    sample = jax.jit(jax.vmap(lambda k: env.task.sample(k, env.view, env.config, qpos0)))
    leaves = [np.asarray(x) for x in jax.tree.leaves(jax.device_get(sample(keys)))]
    seen = {}
    scene = [seen.setdefault(b"".join(np.ascontiguousarray(x[b]).tobytes() for x in leaves), len(seen))
             for b in range(keys.shape[0])]
    return np.array([scene.index(i) for i in range(len(seen))]), np.array(scene)


@pytest.fixture(scope="module", params=TASKS)
def run(request):
    """The B = 8 expert episodes of reset keys ``split(key(7), B)``: each distinct scene is run
    once and its episode is copied to the rows that drew it, so every test sees all B episodes."""
    env = make_env(EnvConfig(task=request.param, image_size=RES, position_jitter=0.0))
    pf, rf = make_expert(env, 5)
    keys = jax.random.split(jax.random.key(7), B)
    first, scene = _distinct_scenes(env, keys)
    n = first.size
    roll = make_rollout(env, pf, n, reset_fn=rf, privileged=True, record=True,
                        max_steps=BUDGET[request.param])
    res = jax.device_get(roll(expert_state(n), keys[first]))
    rows, steps = (lambda x: np.asarray(x)[scene]), (lambda x: np.asarray(x)[:, scene])
    res = res._replace(success=rows(res.success), length=rows(res.length),
                       final_state=jax.tree.map(rows, res.final_state),
                       policy_state=jax.tree.map(rows, res.policy_state),
                       **{k: jax.tree.map(steps, getattr(res, k))
                          for k in ("frames", "actions", "done", "proprio", "info", "executed")})
    return env, res


def _img(res, t, b):
    return np.concatenate([res.frames[c][t, b] for c in CAMERAS]).astype(np.float32)


def _diff(res, tb1, tb2):
    return float(np.abs(_img(res, *tb1) - _img(res, *tb2)).mean())


def _at(info, t, b, key):
    return np.asarray(info[key][t, b])


def _last(mask_tb, b):
    ts = np.flatnonzero(mask_tb[:, b])
    assert ts.size, f"episode {b}: the expected moment never occurred"
    return int(ts[-1])


def _near(x, y, tol=2e-3):
    return np.linalg.norm(np.asarray(x) - np.asarray(y), axis=-1) < tol


def test_expert_succeeds(run):
    env, res = run
    assert res.success.sum() >= B - 1, (env.config.task, res.success, res.length,
                                         f"recorded {res.actions.shape[0]} steps (BUDGET)")
    assert np.all(res.length[res.success] <= env.max_steps)


def test_subgoals_are_ordered_progress(run):
    """``info["subgoals"]`` starts at 0, never decreases, equals the task's ``n_subgoals``
    exactly in the episodes that succeed, and the expert passes through every count on the way."""
    env, res = run
    g = np.asarray(res.info["subgoals"])  # [T, B], before each step
    final = np.asarray(res.final_state.metrics["subgoals"])
    assert env.n_subgoals >= 2 and np.all(g[0] == 0)
    assert np.all(np.diff(g, axis=0) >= 0) and np.all(final >= g[-1])
    np.testing.assert_array_equal(final == env.n_subgoals, res.success)
    for k in range(env.n_subgoals):
        assert np.all([(g[:, b] == k).any() for b in np.flatnonzero(res.success)]), k


def test_observation_contract(run):
    env, res = run
    T = res.actions.shape[0]
    for c in CAMERAS:
        assert res.frames[c].shape == (T, B, RES, RES, 3) and res.frames[c].dtype == np.uint8
    assert res.proprio.shape == (T, B, 4) and res.proprio.dtype == np.float32
    obs = res.final_state.obs
    assert set(obs) == {"images", "proprio", "instruction", "task_id"}  # no step/phase/counter
    assert np.all(obs["task_id"] == TASK_NAMES.index(env.config.task))
    # proprio is the hand position and finger offset (privileged info agrees)
    np.testing.assert_allclose(res.proprio[..., :3], res.info["hand"], atol=1e-6)
    np.testing.assert_allclose(res.proprio[..., 3], res.info["fingers"].mean(-1), atol=1e-6)
    # images actually vary over an episode (the renderer sees the hand move), a third of the way
    # through the task's full-length recording (its own step limit, in whole 5-step calls)
    t = -(-env.max_steps // 5) * 5 // 3
    assert t < T and _diff(res, (0, 0), (t, 0)) > DIFFERENT


def test_finished_episodes_stop(run):
    env, res = run
    for b in range(B):
        L = int(res.length[b])
        assert not res.done[:L, b].any() and res.done[L:, b].all()
        assert np.all(res.actions[L:, b] == 0)
        if L + 1 < res.actions.shape[0]:
            np.testing.assert_array_equal(res.proprio[L:, b], np.broadcast_to(res.proprio[L, b],
                                                                             res.proprio[L:, b].shape))
        if L < res.actions.shape[0]:  # frozen to the end: the views, the privileged state, the final state
            for x in (*res.frames.values(), *res.info.values()):
                np.testing.assert_array_equal(x[L:, b], np.broadcast_to(x[L, b], x[L:, b].shape))
            np.testing.assert_array_equal(res.final_state.obs["proprio"][b], res.proprio[L, b])
            assert int(res.final_state.metrics["length"][b]) == L


@pytest.fixture(scope="module")
def replayed(run):
    """The expert's plan replayed one step at a time: (resync moves, plan position [T', B])."""
    env, res = run
    index = []
    moved = replay_expert_plan(env, res, plan_index=index)
    return moved, np.stack(index)


def test_memory_decision_follows_the_first_stage(run, replayed):
    """``Task.decision_waypoint`` (where ``eval --handover`` hands the episode to the policy):
    in every successful expert episode the plan reaches it, and the first step it stands there
    has met exactly ``Task.decision_subgoal`` subgoals, the next not before the following
    step (the first stage is done, what comes next is the memory's to tell)."""
    env, res = run
    _, idx = replayed
    w, k = env.task.decision_waypoint, env.task.decision_subgoal
    assert w is not None and 1 <= k < env.n_subgoals, (w, k)
    g = np.asarray(res.info["subgoals"])
    for b in np.flatnonzero(res.success):
        at = np.flatnonzero(idx[:, b] >= w)
        assert at.size, f"episode {b}: the plan never reached waypoint {w}"
        t = int(at[0])
        assert g[t, b] == k and (t == 0 or g[t - 1, b] <= k), (b, t, g[max(t - 1, 0):t + 2, b])


def test_expert_decides_right_after_the_decision_point(run, replayed):
    """``info["decision"]`` (``Task.decision`` latched by the env): 0 until the plan reaches the
    memory decision, then the expert, which knows the hidden state, commits right (1) in every
    episode it solves, and the latch never changes after."""
    env, res = run
    _, idx = replayed
    d = np.asarray(res.info["decision"])
    final = np.asarray(res.final_state.metrics["decision"])
    for b in np.flatnonzero(res.success):
        t = int(np.flatnonzero(idx[:, b] >= env.task.decision_waypoint)[0])
        assert np.all(d[:t, b] == 0), (b, t, d[:t, b])
        assert final[b] == 1 and set(np.unique(d[t:, b])) <= {0, 1}, (b, final[b])
        first = t + int(np.flatnonzero(d[t:, b] != 0)[0]) if (d[t:, b] != 0).any() else None
        assert first is None or np.all(d[first:, b] == 1)


def test_decision_options_name_where_the_expert_heads(run, replayed):
    """``Task.decision_options`` (``eval.choice_probe``): from the memory decision of every
    solved episode, the expert's next 10 steps travel towards the option marked right (the
    expert knows the hidden fact), by the probe's own classifier; a task without options is one
    whose first move after the decision is shared (``return_to_pad`` picks the cube off the tray
    either way)."""
    from tempofit_jax.eval.choice_probe import RIGHT, classify

    env, res = run
    _, idx = replayed
    one = lambda t, b: {k: jnp.asarray(np.asarray(v)[t, b]) for k, v in res.info.items()}
    opts = env.task.decision_options(one(0, 0))
    if env.config.task == "return_to_pad":
        assert opts is None
        return
    assert opts is not None
    for b in np.flatnonzero(res.success):
        t = int(np.flatnonzero(idx[:, b] >= env.task.decision_waypoint)[0])
        xy, valid, right = (np.asarray(x) for x in env.task.decision_options(one(t, b)))
        assert xy.ndim == 2 and xy.shape[1] == 2 and valid.shape == (xy.shape[0],) and valid[right]
        assert valid.sum() >= 2, f"episode {b}: only one option at the decision"
        got = classify(res.actions[t:t + 10, b][None, None], res.info["hand"][t, b, :2][None], xy[None],
                       valid[None], right[None], max_delta=env.config.max_delta, still=0.02)
        assert got[0, 0] == RIGHT, (b, t, res.actions[t:t + 10, b, :2].sum(0), xy, right)


def test_resync_is_a_fixed_point_of_the_experts_own_plan(run, replayed):
    """Replaying the expert's planner one step at a time on the recorded states reproduces every
    recorded action (the episodes were planned 5 steps at a time: the planner's own target
    integrator is the env's, up to float rounding of the targets at a held waypoint), and at every step ``Task.resync`` keeps the plan position it had
    reached: resyncing never changes the expert's own episodes (it acts only on states a
    learner drove to)."""
    env, _ = run
    moved, _ = replayed
    assert moved == 0, f"{env.config.task}: resync moved the expert's own plan {moved} times"


def _assert_ambiguous(res, tb1, tb2):
    d = _diff(res, tb1, tb2)
    a1, a2 = res.actions[tb1], res.actions[tb2]
    assert d < SAME, f"views differ by {d:.2f}"
    assert np.linalg.norm(a1 - a2) > 0.3, f"expert actions agree: {a1} vs {a2}"


def _cross_episode(res, key, moment):
    """Episodes with different hidden ``info[key]`` at the same moment: same view."""
    hidden = res.info[key][0]
    vals = np.unique(hidden)
    assert vals.size >= 2, f"batch has only {key}={vals}"
    picks = [int(np.flatnonzero((hidden == v) & res.success)[0]) for v in vals[:2]]
    t = [_last(moment, b) for b in picks]
    _assert_ambiguous(res, (t[0], picks[0]), (t[1], picks[1]))


def test_ambiguity(run):
    env, res = run
    info, task = res.info, env.config.task
    home = _near(info["hand"], S.HAND_HOME) & _near(info["target"], S.HAND_HOME)
    b = int(np.flatnonzero(res.success)[0])
    if task == "stove_toggle":  # home before vs after the switch press
        t1 = _last(home & (info["switch_count"][..., 0] == 1), b)
        _assert_ambiguous(res, (0, b), (t1, b))
    elif task == "button_sequence":  # home after one press vs after two
        t1 = _last(home & (info["progress"] == 1), b)
        t2 = _last(home & (info["progress"] == 2), b)
        _assert_ambiguous(res, (t1, b), (t2, b))
    elif task == "cup_shell_game":  # home after covering, cube under different cups
        _cross_episode(res, "cube_slot", home & info["covered"])
    elif task == "return_to_pad":  # cube lifted off the tray after the press, different pads
        hand = info["hand"]
        moment = ((info["button_count"][..., 0] > 0) & _near(hand[..., :2], pads.TRAY)
                  & (info["objects"][..., 0, 2] > 0.1) & (np.abs(hand[..., 2] - 0.22) < 2e-3))
        _cross_episode(res, "start_pad", moment)
    elif task == "two_drawers":  # above the button after the press, cube in different drawers
        hand = info["hand"]
        moment = ((info["button_count"][..., 0] > 0) & _near(hand[..., :2], drawers.BUTTON)
                  & (hand[..., 2] > 0.125))
        _cross_episode(res, "drawer", moment)
    elif task == "two_in_bin":
        _bin_ambiguity(env, res, opaque=True)


def _bin_states(env, res):
    """One vs two cubes in the bin with the same two cubes left on the table."""
    b = 0
    inb = np.array([binmod.BIN[0], binmod.BIN[1], S.CUBE_HALF], np.float32)
    s0, s1 = (np.append(binmod.SLOTS[i], S.CUBE_HALF) for i in (0, 1))
    parked = np.array([0.0, -2.5, S.CUBE_HALF], np.float32)
    one_in = np.stack([inb, s0, s1, parked])  # 3 cubes, one already in the bin
    two_in = np.stack([inb, inb, s0, s1])  # 4 cubes, two already in the bin
    data = jax.tree.map(lambda x: x[b], res.final_state.data)
    qpos0 = env.view.set_hand(jnp.asarray(data.qpos), jnp.asarray(S.HAND_HOME), S.FINGER_OPEN)
    render = jax.jit(env.render_qpos)
    imgs = [np.asarray(render(data, env.view.set_objects(qpos0, jnp.asarray(p)))).astype(np.float32)
            for p in (one_in, two_in)]

    def press_done(objects):  # the privileged outcome of pressing "done" in that state
        info = {"hand": jnp.array([*binmod.DONE, S.HAND_LOW[2]]), "objects": jnp.asarray(objects),
                "grip": jnp.float32(1.0), "fingers": jnp.zeros(2)}
        out = env.task.update(info, env.config)
        return bool(out["success"]), bool(out["failure"])

    return imgs, press_done(one_in), press_done(two_in)


def _bin_ambiguity(env, res, opaque):
    imgs, one, two = _bin_states(env, res)
    assert one == (False, True) and two == (True, False)  # "done" is wrong in one, right in two
    d = float(np.abs(imgs[0] - imgs[1]).mean())
    assert d < SAME, d
    # the view does see cubes: removing the table cubes changes it
    assert _diff(res, (0, 0), (res.length[0] - 1, 0)) > DIFFERENT


def test_open_bin_control_shows_the_count():
    """The Markovian control: fixed count, open bin; the same construction is not ambiguous
    there (only 3 cubes exist, so 'two in' leaves one on the table)."""
    env = make_env(EnvConfig(task="two_in_bin_open", image_size=RES, position_jitter=0.0))
    st = jax.jit(env.reset)(jax.random.key(0))
    assert int(st.info["n_cubes"]) == 3
    inb = np.array([binmod.BIN[0], binmod.BIN[1], S.CUBE_HALF], np.float32)
    s0, s1 = (np.append(binmod.SLOTS[i], S.CUBE_HALF) for i in (0, 1))
    parked = np.array([0.0, -2.5, S.CUBE_HALF], np.float32)
    render = jax.jit(env.render_qpos)
    q = env.view.set_hand(st.data.qpos, jnp.asarray(S.HAND_HOME), S.FINGER_OPEN)
    one = np.asarray(render(st.data, env.view.set_objects(q, jnp.asarray(np.stack([inb, s0, s1, parked])))))
    two = np.asarray(render(st.data, env.view.set_objects(q, jnp.asarray(np.stack([inb, inb, s0, parked])))))
    assert np.abs(one.astype(np.float32) - two).mean() > 0.5
    # bin contents are visible from the base camera in the open bin: a cube in it changes the view
    empty = np.asarray(render(st.data, env.view.set_objects(q, jnp.asarray(np.stack([s0, s1, parked, parked])))))
    inside = np.asarray(render(st.data, env.view.set_objects(q, jnp.asarray(np.stack([s0, s1, inb, parked])))))
    assert np.abs(empty[0].astype(np.float32) - inside[0]).max() > 30


@pytest.mark.parametrize("task", ["two_in_bin"])  # the control variant shares the sampler (count 3)
def test_bin_cubes_take_slots_in_order(task):
    """The expert's picks (cube 0, then cube 1) must be visible: over 256 resets the used cubes
    sit in strictly increasing slot order, every occupied subset of slots occurs (the layout
    stays uniformly random), and unused cubes are parked."""
    no_images = lambda m, cams, h, w, **kw: (lambda d: jnp.zeros((len(cams), 1, 1, 3), jnp.uint8))
    env = make_env(EnvConfig(task=task, image_size=8, position_jitter=0.0), renderer_factory=no_images)
    st = jax.device_get(jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(3), 256)))
    objs, n = np.asarray(st.info["objects"])[..., :2], np.asarray(st.info["n_cubes"])
    subsets = set()
    for b in range(256):
        d = np.linalg.norm(objs[b, :, None] - binmod.SLOTS[None], axis=-1)  # [cubes, slots]
        used = d[: n[b]].argmin(-1)
        assert np.all(d[: n[b]].min(-1) < 1e-5), "a used cube is off its slot"
        assert np.all(np.diff(used) > 0), (b, used)
        assert np.all(objs[b, n[b]:, 1] < -2.0)  # parked
        subsets.add(tuple(used))
    counts = binmod.PutTwoInBin(opaque=task == "two_in_bin").counts
    from math import comb
    assert len(subsets) == sum(comb(len(binmod.SLOTS), c) for c in counts)
