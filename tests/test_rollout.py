"""rollout(): replanning, done masks, reset_fn, batch independence, errors, and the hand's
response to actions (one env, one compile per rollout configuration)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tempofit_jax.envs import EnvConfig, make_env
from tempofit_jax.envs import scene as S
from tempofit_jax.envs.rollout import ActionPerturbation, TemporalEnsemble, make_rollout

B, K, AH, MAX = 4, 3, 5, 14


@pytest.fixture(scope="module")
def env():
    return make_env(EnvConfig(task="button_sequence", image_size=8, max_steps=MAX))


def _policy(state, obs):
    """Chunk whose action j of call c is (dx, dy, dz, grip) = per-episode pattern scaled by
    (c, j); also records how often it was called and what reset_fn saw."""
    c = state["calls"]
    b = jnp.arange(obs["proprio"].shape[0], dtype=jnp.float32)
    j = jnp.arange(AH, dtype=jnp.float32)
    dx = jnp.where(b[:, None] == 1, -1.0, 0.5) * jnp.ones((1, AH))
    dz = (0.1 * c[:, None].astype(jnp.float32) + 0.01 * j[None]) * jnp.ones_like(dx)
    chunk = jnp.stack([dx, jnp.zeros_like(dx), -dz, -jnp.ones_like(dx)], -1)
    return chunk, dict(state, calls=c + 1)


def _reset(state, done):
    return dict(state, resets=state["resets"] + done.astype(jnp.int32))


@pytest.fixture(scope="module")
def result(env):
    run = make_rollout(env, _policy, B, replan_every=K, reset_fn=_reset, record=True)
    ps = {"calls": jnp.zeros(B, jnp.int32), "resets": jnp.zeros(B, jnp.int32)}
    return jax.device_get(run(ps, jax.random.key(0)))


def test_replanning_executes_first_k_of_each_chunk(result):
    n_calls = math.ceil(MAX / K)
    assert np.all(result.policy_state["calls"] == n_calls)
    T = n_calls * K
    assert result.actions.shape == (T, B, 4)
    for t in range(T):
        c, j = divmod(t, K)
        live = ~result.done[t]
        want_dz = -(0.1 * c + 0.01 * j)
        np.testing.assert_allclose(result.actions[t, live, 2], want_dz, atol=1e-6)


def test_done_masks_and_reset_fn(result):
    # nothing succeeds with this policy: every episode ends at the step budget
    assert np.all(result.length == MAX) and not result.success.any()
    assert np.all(result.final_state.done)
    assert np.all(result.actions[MAX:] == 0)
    # reset_fn is called after every chunk with all finished episodes: finished once the
    # budget is spent, i.e. after the chunk that contains step MAX and every chunk after it
    n_calls = math.ceil(MAX / K)
    assert np.all(result.policy_state["resets"] == n_calls - (MAX - 1) // K)


def test_hand_follows_integrated_target(result):
    """Episode 0 moves +x at 0.5 * max_delta per step: the commanded target is the exact
    integral (clipped to the workspace) and the hand tracks it within a few mm."""
    d = 0.5 * 0.02
    tx = np.minimum(S.HAND_HOME[0] + d * np.arange(1, MAX + 1), S.HAND_HIGH[0])
    hand = result.proprio[1:MAX, 0, 0]
    np.testing.assert_allclose(result.final_state.info["target"][0, 0], tx[-1], atol=1e-6)
    assert np.all(np.diff(hand) > 0)  # monotone
    assert abs(hand[-1] - tx[-2]) < 0.02  # lag below one second of motion
    # episode 1 moves -x at full speed and is clipped at the workspace limit
    np.testing.assert_allclose(result.final_state.info["target"][1, 0],
                               max(S.HAND_HOME[0] - 0.02 * MAX, S.HAND_LOW[0]), atol=1e-6)


def test_episodes_are_independent(env):
    """Changing episode 1's actions leaves episode 0's trajectory bit-identical."""
    def pol(state, obs):
        a = jnp.zeros((B, AH, 4)).at[:, :, 0].set(0.5).at[1, :, 1].set(state["scale"])
        return a, state

    run = make_rollout(env, pol, B, replan_every=AH, max_steps=5, record=True)
    outs = [jax.device_get(run({"scale": jnp.float32(s)}, jax.random.key(1))) for s in (1.0, -1.0)]
    np.testing.assert_array_equal(outs[0].proprio[:, 0], outs[1].proprio[:, 0])
    np.testing.assert_array_equal(outs[0].frames["base"][:, 0], outs[1].frames["base"][:, 0])
    assert not np.array_equal(outs[0].proprio[:, 1], outs[1].proprio[:, 1])


def test_bad_chunk_shapes_raise(env):
    def short(state, obs):
        return jnp.zeros((B, 2, 4)), state

    def wide(state, obs):
        return jnp.zeros((B, 5, 7)), state

    with pytest.raises(ValueError, match="horizon 2 < replan_every=3"):
        make_rollout(env, short, B, replan_every=3)({}, jax.random.key(0))
    with pytest.raises(ValueError, match=r"shape \[B=4, AH, 4\], got \(4, 5, 7\)"):
        make_rollout(env, wide, B)({}, jax.random.key(0))
    with pytest.raises(ValueError, match="replan_every must be >= 1"):
        make_rollout(env, wide, B, replan_every=0)
    # a budget beyond the env's own limit would be cut there without a word: refused
    with pytest.raises(ValueError, match=rf"max_steps must be in \[1, env.max_steps={env.max_steps}\].*got "
                                         rf"{env.max_steps + 1}"):
        make_rollout(env, wide, B, max_steps=env.max_steps + 1)


# ---------------------------------------------------------------- DART-style perturbation
PERT = ActionPerturbation(prob=0.3, max_len=3, scale=0.8)


@pytest.fixture(scope="module")
def perturbed(env, result):
    """The policy of ``result`` with bursts, from the same reset keys (given per row, so a
    2-episode batch of the same keys can be compared)."""
    ps = {"calls": jnp.zeros(B, jnp.int32), "resets": jnp.zeros(B, jnp.int32)}
    keys = jax.random.split(jax.random.key(0), B)  # what result's run(ps, key(0)) splits
    run_p = make_rollout(env, _policy, B, replan_every=K, reset_fn=_reset, record=True, perturb=PERT)
    perm = np.array([2, 3, 0, 1])
    return keys, jax.device_get(run_p(ps, keys)), result, (perm, jax.device_get(run_p(ps, keys[perm])))


def test_perturbation_keeps_labels_and_grip(perturbed):
    """Recorded actions are the policy's; executed ones differ only in translation, in bursts of
    1 ... max_len steps of one constant direction within [-scale, scale]."""
    _, rp, r0, _ = perturbed
    np.testing.assert_array_equal(rp.actions, r0.actions)  # labels do not see the bursts
    np.testing.assert_array_equal(r0.executed, r0.actions)  # no perturbation: nothing changes
    np.testing.assert_array_equal(rp.executed[..., 3], rp.actions[..., 3])
    live = ~rp.done
    diff = np.any(rp.executed[..., :3] != rp.actions[..., :3], -1) & live
    assert 0.1 < diff[live].mean() < 0.9  # bursts happen, not always
    assert np.all(np.abs(rp.executed[..., :3][diff]) <= PERT.scale)
    assert np.all(rp.executed[rp.done] == 0)  # finished episodes stay still
    for b in range(B):
        t = 0
        while t < diff.shape[0]:
            if not diff[t, b]:
                t += 1
                continue
            run = 1
            while t + run < diff.shape[0] and diff[t + run, b] and np.array_equal(
                    rp.executed[t + run, b, :3], rp.executed[t, b, :3]):
                run += 1
            assert run <= PERT.max_len
            t += run


def test_perturbed_hand_follows_executed_actions(perturbed):
    """The commanded target integrates the executed (not the recorded) actions: float64 NumPy."""
    _, rp, _, _ = perturbed
    tgt = np.asarray(S.HAND_HOME, np.float64)[None].repeat(B, 0)
    for t in range(MAX):
        step = np.where(rp.done[t][:, None], 0.0, rp.executed[t, :, :3].astype(np.float64))
        tgt = np.clip(tgt + 0.02 * step, S.HAND_LOW, S.HAND_HIGH)
    np.testing.assert_allclose(rp.final_state.info["target"], tgt, atol=1e-5)


def test_perturbation_is_per_episode(perturbed):
    """An episode's bursts depend on its reset key only, not on its row in the batch: the same
    compiled rollout with the keys in another order moves the burst pattern with them (compared
    while both copies of an episode are live; the policy's pattern depends on the row)."""
    _, rp, _, (perm, rq) = perturbed
    burst = lambda r: np.any(r.executed[..., :3] != r.actions[..., :3], -1)
    bp, bq = burst(rp)[:, perm], burst(rq)
    live = ~rp.done[:, perm] & ~rq.done
    assert live.sum() > 20
    np.testing.assert_array_equal(bp[live], bq[live])


def test_grip_close_bursts(env, perturbed):
    """``grip_close=1``: the same bursts (same translation, same steps: the close has its own
    random stream) now also close the gripper where the policy commands it open (the mirrored
    command |grip|), only during the bursts; closed commands and the labels are kept."""
    keys, rp, _, _ = perturbed
    ps = {"calls": jnp.zeros(B, jnp.int32), "resets": jnp.zeros(B, jnp.int32)}
    rg = jax.device_get(make_rollout(env, _policy, B, replan_every=K, reset_fn=_reset, record=True,
                                     perturb=PERT._replace(grip_close=1.0))(ps, keys))
    live = ~rp.done & ~rg.done
    assert live.sum() > 20
    np.testing.assert_array_equal(rg.actions[live], rp.actions[live])
    np.testing.assert_array_equal(rg.executed[..., :3][live], rp.executed[..., :3][live])
    burst = np.any(rp.executed[..., :3] != rp.actions[..., :3], -1)
    g = rp.actions[..., 3]
    want = np.where(burst, np.abs(g), g)
    np.testing.assert_array_equal(rg.executed[..., 3][live], want[live])
    closed = live & burst & (g < 0)
    assert closed.sum() > 0 and np.all(rg.executed[..., 3][closed] > 0)  # open commands were closed


def test_bad_perturbation_raises(env):
    for bad, what in ((ActionPerturbation(prob=1.5), "prob"), (ActionPerturbation(max_len=0), "max_len"),
                      (ActionPerturbation(scale=0.0), "scale"), (ActionPerturbation(grip_close=1.5), "grip_close")):
        with pytest.raises(ValueError, match=f"ActionPerturbation.{what}"):
            make_rollout(env, _policy, B, replan_every=K, perturb=bad)


def test_perturbed_demos_need_per_step_labels():
    """DART demos must re-plan every step (a k-step plan's labels would not answer the bursts)."""
    from tempofit_jax.train.configs import DataConfig

    with pytest.raises(ValueError, match="needs replan_every=1"):
        DataConfig(perturb_prob=0.05)
    with pytest.raises(ValueError, match="perturb_prob must be >= 0"):
        DataConfig(perturb_prob=-0.1, replan_every=1)
    assert DataConfig().perturbation() is None
    assert DataConfig(perturb_prob=0.05, replan_every=1).perturbation() == ActionPerturbation(0.05, 4, 1.0)
    assert DataConfig(perturb_prob=0.05, replan_every=1, perturb_grip_close=0.3).perturbation().grip_close == 0.3
    with pytest.raises(ValueError, match="grip_close must be in"):
        DataConfig(perturb_prob=0.05, replan_every=1, perturb_grip_close=2.0)


# ---------------------------------------------------------------- learner takeover (DAgger-style)
KD, SWITCH = 4, 10


def _driver(state, obs):
    """A learner whose call c returns the chunk (0.1 c + 0.01 j, -0.2, 0, 0.5) for j < AH."""
    c = state["calls"].astype(jnp.float32)
    j = jnp.arange(AH, dtype=jnp.float32)
    n = obs["proprio"].shape[0]
    dx = jnp.broadcast_to(0.1 * c + 0.01 * j[None], (n, AH))
    chunk = jnp.stack([dx, jnp.full_like(dx, -0.2), jnp.zeros_like(dx), jnp.full_like(dx, 0.5)], -1)
    return chunk, {"calls": state["calls"] + 1}


@pytest.fixture(scope="module")
def taken_over(env):
    from tempofit_jax.envs.rollout import Takeover

    keys = jax.random.split(jax.random.key(5), B)
    ps = ({"calls": jnp.zeros(B, jnp.int32), "resets": jnp.zeros(B, jnp.int32)}, {"calls": jnp.zeros((), jnp.int32)})
    run = make_rollout(env, _policy, B, replan_every=1, reset_fn=_reset, record=True,
                       takeover=Takeover(_driver, replan_every=KD, max_switch=SWITCH))
    return keys, jax.device_get(run(ps, keys))


def test_takeover_executes_the_learner_then_the_labels(taken_over):
    """Before an episode's switch step the learner's chunk actions are executed in turn (a new
    chunk every KD steps); from it on, the recorded actions (the rollout policy's, asked every
    step) are. The labels never see the learner."""
    from tempofit_jax.envs.rollout import switch_steps

    keys, r = taken_over
    sw = np.asarray(switch_steps(keys, SWITCH))
    assert np.all((sw >= 0) & (sw <= SWITCH)) and len(np.unique(sw)) > 1
    T = r.actions.shape[0]
    t = np.arange(T)[:, None]
    live = ~r.done
    np.testing.assert_array_equal(r.driven, (t < sw[None]) & live)
    want = np.stack([np.broadcast_to(0.1 * (t // KD) + 0.01 * (t % KD), (T, B)), np.full((T, B), -0.2),
                     np.zeros((T, B)), np.full((T, B), 0.5)], -1).astype(np.float32)
    np.testing.assert_allclose(r.executed[r.driven], want[r.driven], rtol=0, atol=1e-6)
    after = live & ~r.driven
    assert after.sum() > 0
    np.testing.assert_array_equal(r.executed[after], r.actions[after])
    # labels: _policy's pattern, called once per step (its call counter = the step)
    dz = 0.1 * t
    np.testing.assert_allclose(-r.actions[..., 2][live], np.broadcast_to(dz, (T, B))[live], atol=1e-6)
    assert int(r.policy_state[1]["calls"]) == math.ceil(T / KD)
    assert np.all(r.executed[r.done] == 0)


def test_takeover_hand_follows_executed_actions(taken_over):
    """The hand's target integrates what was executed (learner, then expert; the env clips
    actions to [-1, 1]): float64 NumPy."""
    _, r = taken_over
    tgt = np.asarray(S.HAND_HOME, np.float64)[None].repeat(B, 0)
    for t in range(r.executed.shape[0]):
        step = np.where(r.done[t][:, None], 0.0, np.clip(r.executed[t, :, :3].astype(np.float64), -1, 1))
        tgt = np.clip(tgt + 0.02 * step, S.HAND_LOW, S.HAND_HIGH)
    np.testing.assert_allclose(r.final_state.info["target"], tgt, atol=1e-5)


def test_bad_takeover_raises(env):
    from tempofit_jax.envs.rollout import Takeover

    with pytest.raises(ValueError, match="takeover needs replan_every=1"):
        make_rollout(env, _policy, B, replan_every=K, takeover=Takeover(_driver))
    for bad, what in ((Takeover(_driver, replan_every=0), "replan_every"), (Takeover(_driver, max_switch=-1), "max_switch"),
                      (Takeover(None), "policy_fn")):
        with pytest.raises(ValueError, match=f"Takeover.{what}"):
            make_rollout(env, _policy, B, replan_every=1, takeover=bad)


def _chunky(state, obs):
    """A chunk that differs per call, row, step and action dim (small: no workspace clipping
    matters for the recorded actions)."""
    c = state["calls"].astype(jnp.float32)
    b = jnp.arange(obs["proprio"].shape[0], dtype=jnp.float32)
    j = jnp.arange(AH, dtype=jnp.float32)
    d = jnp.arange(4, dtype=jnp.float32)
    chunk = 0.3 * jnp.sin(1.7 * c[:, None, None] + 0.9 * j[None, :, None] + 0.5 * b[:, None, None]
                          + 1.3 * d[None, None, :])
    return chunk, dict(state, calls=state["calls"] + 1)


def _ensembled_reference(coeff, steps):
    """float64 NumPy: at step t the chunks of calls s in (t - AH, t] predict step t at offset
    t - s; the i-th oldest of them weighs exp(-coeff * i)."""
    out = np.zeros((steps, B, 4))
    for t in range(steps):
        calls = list(range(max(0, t - AH + 1), t + 1))
        num, den = 0.0, 0.0
        for i, s in enumerate(calls):
            c = np.full(B, s, np.float64)
            b = np.arange(B, dtype=np.float64)
            pred = 0.3 * np.sin(1.7 * c[:, None] + 0.9 * (t - s) + 0.5 * b[:, None] + 1.3 * np.arange(4.0)[None])
            w = np.exp(-coeff * i)
            num, den = num + w * pred, den + w
        out[t] = num / den
    return out


@pytest.mark.parametrize("coeff", [0.0, 0.5])
def test_temporal_ensemble_matches_float64_reference(env, coeff):
    run = make_rollout(env, _chunky, B, replan_every=1, record=True, ensemble=TemporalEnsemble(coeff))
    res = jax.device_get(run({"calls": jnp.zeros(B, jnp.int32)}, jax.random.key(3)))
    want = _ensembled_reference(coeff, MAX)
    live = ~res.done[:MAX]
    assert live[:MAX - 1].all()
    np.testing.assert_allclose(res.actions[:MAX][live], want[live], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(res.executed[:MAX][live], want[live], rtol=1e-5, atol=1e-6)
    # without ensembling the executed action is the newest chunk's first: not the same
    plain = jax.device_get(make_rollout(env, _chunky, B, replan_every=1, record=True)(
        {"calls": jnp.zeros(B, jnp.int32)}, jax.random.key(3)))
    assert not np.allclose(plain.actions[1:MAX - 1], res.actions[1:MAX - 1], atol=1e-3)
    np.testing.assert_allclose(plain.actions[0], res.actions[0], rtol=1e-6)  # one prediction only


def test_bad_temporal_ensemble_raises(env):
    with pytest.raises(ValueError, match="temporal ensembling needs replan_every=1"):
        make_rollout(env, _chunky, B, replan_every=2, ensemble=TemporalEnsemble(0.1))
    for bad in (-1.0, float("nan"), True):
        with pytest.raises(ValueError, match=r"TemporalEnsemble.coeff: expected a finite float in \[0, 1000\]"):
            make_rollout(env, _chunky, B, replan_every=1, ensemble=TemporalEnsemble(bad))


HK, HSTEPS = 2, 4  # hold commitment: re-plan every 2 steps, commit 4 to a chunk that starts still


def _holding(state, obs):
    """Chunk of call c for episode b: it starts with two still actions when (c + b) % 3 == 0,
    else it moves from its first action; the grip value names (c, j), so every executed action
    tells which chunk and offset it came from."""
    c = state["calls"].astype(jnp.float32)
    b = jnp.arange(obs["proprio"].shape[0], dtype=jnp.float32)
    j = jnp.arange(AH, dtype=jnp.float32)
    still = (jnp.mod(c[:, None] + b[:, None], 3.0) == 0) & (j[None] < 2)
    move = jnp.where(still, 0.0, 0.4)
    grip = 0.1 * c[:, None] + 0.01 * j[None] - 0.5
    chunk = jnp.stack([move, 0.5 * move, -0.25 * move, grip * jnp.ones_like(move)], -1)
    return chunk, dict(state, calls=state["calls"] + 1)


def _logging_holding(state, obs):
    """_holding, also logging the rollout's ``acting`` mask of each call in ``state["acting"]``."""
    chunk, new = _holding(state, obs)
    return chunk, dict(new, acting=state["acting"].at[:, state["calls"][0]].set(obs["acting"]))


def _commit_walk(b, n_calls, acting):
    """The commitment rule for episode b of ``_holding`` (re-plan every HK, commit HSTEPS), in
    NumPy: yields (step t, call c, offset j) of every executed action, after checking that the
    logged ``acting`` [B, n_calls] marks the call whose chunk runs and none it commits over."""
    t, c = 0, 0
    while c < n_calls:
        span = HSTEPS if (c + b) % 3 == 0 else HK
        assert acting[b, c] and not acting[b, c + 1:c + span // HK].any()
        for j in range(min(span, n_calls * HK - t)):
            yield t, c, j
            t += 1
        c += span // HK


def test_hold_commit_executes_a_still_chunk_for_its_steps(env):
    """With HoldCommit(steps=4) and re-planning every 2 steps, a chunk that starts still runs
    its actions 0..3 over two calls (the second call's chunk is dropped for that episode); any
    other chunk runs its first 2. The policy is still called every 2 steps. Checked against the
    grip labels (which chunk, which offset) step by step, against a plain NumPy walk."""
    from tempofit_jax.envs.rollout import HoldCommit

    n_calls = math.ceil(MAX / HK)
    run = make_rollout(env, _logging_holding, B, replan_every=HK, record=True, hold_commit=HoldCommit(HSTEPS, 0.15))
    res = jax.device_get(run({"calls": jnp.zeros(B, jnp.int32), "acting": jnp.zeros((B, n_calls), bool)},
                             jax.random.key(5)))
    assert np.all(res.policy_state["calls"] == n_calls)
    committed = set()
    for b in range(B):
        for t, c, j in _commit_walk(b, n_calls, res.policy_state["acting"]):
            if res.done[t, b]:
                continue
            np.testing.assert_allclose(res.actions[t, b, 3], 0.1 * c + 0.01 * j - 0.5, atol=1e-6)
            still = (c + b) % 3 == 0 and j < 2
            np.testing.assert_allclose(res.actions[t, b, 0], 0.0 if still else 0.4, atol=1e-6)
            if j >= HK:
                committed.add(b)
    assert committed == set(range(B))  # every episode ran a committed chunk past its first call
    plain = jax.device_get(make_rollout(env, _holding, B, replan_every=HK, record=True)(
        {"calls": jnp.zeros(B, jnp.int32)}, jax.random.key(5)))
    assert not np.allclose(plain.actions[:MAX], res.actions[:MAX])  # the commitment changed what ran


def test_takeover_learner_drives_under_its_hold_commit(env):
    """``Takeover(hold_commit=...)``: before the switch the executed actions follow the learner
    under the commitment rule (the grip labels name (call, offset), walked in NumPy as above,
    the learner re-planning every HK steps), and the learner is told which calls act; the
    labels stay the rollout policy's own every step."""
    from tempofit_jax.envs.rollout import HoldCommit, Takeover, switch_steps

    n_calls = math.ceil(MAX / HK)
    learner = _logging_holding
    keys = jax.random.split(jax.random.key(5), B)
    ds = {"calls": jnp.zeros(B, jnp.int32), "acting": jnp.zeros((B, n_calls), bool)}
    ps = ({"calls": jnp.zeros(B, jnp.int32), "resets": jnp.zeros(B, jnp.int32)}, ds)
    tk = Takeover(learner, replan_every=HK, max_switch=MAX, hold_commit=HoldCommit(HSTEPS, 0.15))
    r = jax.device_get(make_rollout(env, _policy, B, replan_every=1, reset_fn=_reset, record=True, takeover=tk)(ps, keys))
    sw = np.asarray(switch_steps(keys, MAX))
    assert int(r.policy_state[1]["calls"][0]) == n_calls
    checked = 0
    for b in range(B):
        for t, c, j in _commit_walk(b, n_calls, r.policy_state[1]["acting"]):
            if t < min(sw[b], MAX) and not r.done[t, b]:
                assert r.driven[t, b]
                np.testing.assert_allclose(r.executed[t, b, 3], 0.1 * c + 0.01 * j - 0.5, atol=1e-6)
                checked += int(j >= HK)  # an action from a committed chunk's second call
    assert checked > 0
    live = ~r.done
    np.testing.assert_allclose(-r.actions[..., 2][live], np.broadcast_to(0.1 * np.arange(r.actions.shape[0])[:, None],
                                                                        r.actions.shape[:2])[live], atol=1e-6)
    with pytest.raises(ValueError, match="HoldCommit.steps must be a multiple of replan_every=2"):
        make_rollout(env, _policy, B, replan_every=1, takeover=Takeover(learner, HK, hold_commit=HoldCommit(3)))
    with pytest.raises(ValueError, match="Takeover.hold_commit must be a HoldCommit or None"):
        make_rollout(env, _policy, B, replan_every=1, takeover=Takeover(learner, HK, hold_commit=4))
    from tempofit_jax.train.configs import DataConfig

    assert DataConfig(replan_every=1, takeover_episodes_per_task=2, takeover_hold_commit=10).takeover_commit() == HoldCommit(10, 0.15)
    with pytest.raises(ValueError, match="DataConfig.takeover_hold_commit must be an int >= 0"):
        DataConfig(takeover_hold_commit=-1)
    with pytest.raises(ValueError, match="HoldCommit.steps must be a multiple of replan_every=2"):
        DataConfig(takeover_hold_commit=3)


def test_bad_hold_commit_raises(env):
    from tempofit_jax.envs.rollout import HoldCommit
    from tempofit_jax.eval.harness import EvalConfig

    for steps in (2, 3, True, 4.0):
        with pytest.raises(ValueError, match="HoldCommit.steps must be"):
            make_rollout(env, _holding, B, replan_every=HK, hold_commit=HoldCommit(steps))
    with pytest.raises(ValueError, match=r"HoldCommit.tol: expected a finite float"):
        make_rollout(env, _holding, B, replan_every=HK, hold_commit=HoldCommit(4, -0.1))
    with pytest.raises(ValueError, match="does not combine"):
        make_rollout(env, _holding, B, replan_every=1, hold_commit=HoldCommit(2), ensemble=TemporalEnsemble(0.1))
    run = make_rollout(env, _holding, B, replan_every=HK, hold_commit=HoldCommit(6))
    with pytest.raises(ValueError, match=r"HoldCommit.steps=6 > the action chunk horizon 5"):
        run({"calls": jnp.zeros(B, jnp.int32)}, jax.random.key(0))
    for bad in (True, -2, 2.0):
        with pytest.raises(ValueError, match="EvalConfig.hold_commit must be an int >= 0"):
            EvalConfig(hold_commit=bad)
    with pytest.raises(ValueError, match="HoldCommit.steps must be a multiple of replan_every=2"):
        EvalConfig(hold_commit=3, replan_every=2)
    with pytest.raises(ValueError, match="hold_commit and temporal_ensemble"):
        EvalConfig(hold_commit=2, replan_every=1, temporal_ensemble=0.1)
    assert EvalConfig(hold_commit=4, replan_every=2).rollout_kwargs()["hold_commit"] == HoldCommit(4, 0.15)
    assert EvalConfig().rollout_kwargs()["hold_commit"] is None
    from types import SimpleNamespace

    from tempofit_jax.eval.harness import check_hold_commit

    bundle = SimpleNamespace(model=SimpleNamespace(action_horizon=AH))
    check_hold_commit(AH, bundle, "EvaluateArgs")
    with pytest.raises(ValueError, match=r"EvaluateArgs.hold_commit must be at most 5 .* got 6"):
        check_hold_commit(AH + 1, bundle, "EvaluateArgs")


HANDOVER = np.array([0, 3, 7, 1000])  # the step each episode's guide is ready from (1000: never)


def _guide_fn(state, obs):
    """A guide whose every action is (0.4, -0.3, 0.2, 0.6) and whose state counts its calls per
    episode (it must be called every control step)."""
    n = obs["proprio"].shape[0]
    chunk = jnp.broadcast_to(jnp.array([0.4, -0.3, 0.2, 0.6], jnp.float32), (n, 2, 4))
    assert "info" in obs  # privileged, with or without the rollout's own ``privileged``
    return chunk, {"calls": state["calls"] + 1}


def _guided(env, ready_fn):
    from tempofit_jax.envs.rollout import Guide

    guide = Guide(_guide_fn, lambda n: {"calls": jnp.zeros(n, jnp.int32)}, ready_fn)
    run = make_rollout(env, _policy, B, replan_every=K, reset_fn=_reset, record=True, guide=guide)
    ps = {"calls": jnp.zeros(B, jnp.int32), "resets": jnp.zeros(B, jnp.int32)}
    return jax.device_get(run(ps, jax.random.key(0)))


@pytest.fixture(scope="module")
def guided(env):
    """Each guide is ready at its handover step only (``==``): handing over must latch."""
    return _guided(env, lambda s: s["calls"] == jnp.asarray(HANDOVER))


def test_guide_leads_then_the_policy_acts(guided, result):
    """Before an episode's handover step the guide's action is executed; from it on (though
    the guide is ready at that step only: handing over latches) the policy's chunks are. The
    policy is called as usual throughout (its labels are the unguided run's), and
    ``handover`` / ``driven`` record the switch."""
    r = guided
    T = r.actions.shape[0]
    t = np.arange(T)[:, None]
    np.testing.assert_array_equal(r.handover, np.where(HANDOVER < MAX, HANDOVER, -1))
    live = ~r.done
    led = (t < HANDOVER[None]) & live
    np.testing.assert_array_equal(r.driven, led)
    np.testing.assert_allclose(r.executed[led], np.broadcast_to([0.4, -0.3, 0.2, 0.6], (led.sum(), 4)), atol=0)
    after = live & ~led
    np.testing.assert_array_equal(r.executed[after], r.actions[after])
    np.testing.assert_array_equal(r.actions, result.actions)  # the policy saw every call
    np.testing.assert_array_equal(r.policy_state["calls"], result.policy_state["calls"])
    # episode 0 was handed over at once: the unguided episode, state for state
    np.testing.assert_array_equal(r.proprio[:, 0], result.proprio[:, 0])
    np.testing.assert_array_equal(r.final_state.info["target"][0], result.final_state.info["target"][0])
    # the guide's lead moved the others (+x, -y, +z from home)
    assert r.final_state.info["target"][3, 1] < result.final_state.info["target"][3, 1]


def test_bad_guide_raises(env):
    from tempofit_jax.envs.rollout import Guide, HoldCommit

    g = Guide(_guide_fn, lambda n: {"calls": jnp.zeros(n, jnp.int32)}, lambda s: s["calls"] >= 0)
    for kw, what in ((dict(hold_commit=HoldCommit(6)), "hold_commit"), (dict(perturb=ActionPerturbation()), "perturb"),
                     (dict(ensemble=TemporalEnsemble(0.1), replan_every=1), "ensemble")):
        with pytest.raises(ValueError, match=f"guide does not combine with {what}"):
            make_rollout(env, _policy, B, **{"replan_every": K, **kw}, guide=g)
    with pytest.raises(ValueError, match="Guide.ready_fn must be callable"):
        make_rollout(env, _policy, B, replan_every=K, guide=g._replace(ready_fn=3))
    with pytest.raises(ValueError, match="guide must be a Guide"):
        make_rollout(env, _policy, B, replan_every=K, guide=(1, 2, 3))
    bad_ready = g._replace(ready_fn=lambda s: jnp.ones((B + 1,), bool))
    with pytest.raises(ValueError, match=r"Guide.ready_fn must return bool \[B=4\]"):
        make_rollout(env, _policy, B, replan_every=K, guide=bad_ready)(
            {"calls": jnp.zeros(B, jnp.int32), "resets": jnp.zeros(B, jnp.int32)}, jax.random.key(0))
