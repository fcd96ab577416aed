"""The training job end to end on real (truncated) suite demos with a tiny model; pi05_small's budget."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tempofit_jax.eval.bundle import load_bundle
from tempofit_jax.models.pi0 import param_shapes
from tempofit_jax.train.checkpoint import load_params
from tempofit_jax.train.configs import PI05_SMALL, DataConfig, TrainConfig
from tempofit_jax.train.job import TrainArgs, load_frames, run
from tempofit_jax.train.optim import OptimConfig

TASK = "stove_toggle"


def _args(tmp, steps):
    data = DataConfig(tasks=(TASK,), episodes_per_task=2, envs_per_batch=2, image_size=32, only_successful=False)
    cfg = TrainConfig(model="pi05_small_test", out_dir=str(tmp / "run"), steps=steps, batch_size=8, log_every=5,
                      save_every=10, ema_decay=0.9, data=data,
                      optim=OptimConfig(peak_lr=3e-3, warmup_steps=2, end_lr=3e-4))
    return TrainArgs(train=cfg, demo_cache=tmp / "demos.npz", max_steps=15, progress=False)


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("train")
    out = run(_args(tmp, 40), echo=lambda s: None)
    return tmp, out


def test_pi05_small_budget():
    n = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(param_shapes(PI05_SMALL)))
    assert n <= 8_000_000 and 2 * n <= 16 * 2 ** 20
    g, e = PI05_SMALL.paligemma, PI05_SMALL.action_expert
    assert g.depth >= 12 and 256 <= g.width <= 384 and g.num_kv_heads == 1 and e.width * 2 == g.width
    assert len(PI05_SMALL.camera_names) == 2 and 64 <= PI05_SMALL.tokens_per_camera <= 144
    assert 64 <= PI05_SMALL.siglip.image_size <= 128


def test_run_writes_a_loadable_bundle(first_run):
    tmp, out = first_run
    for f in ("params", "model_config.json", "train_config.json", "norm_stats.json", "tokenizer.model",
              "run_info.json", "loss_log.jsonl", "loss_curve.png"):
        assert (out / f).exists(), f
    info = json.loads((out / "run_info.json").read_text())
    assert info["steps"] == 40 and info["resumed_from"] == 0 and info["param_count"] > 0
    assert info["demo_stats"][0]["simulated"] == 2 and info["frames"] == 2 * 15
    raw = load_params(out / "params", dtype=None)
    assert all(x.dtype == jnp.bfloat16 for x in jax.tree.leaves(raw))
    b = load_bundle(out)
    assert b.model.paligemma.depth == 4 and b.adapter.env_action_dim == 4
    # the demo cache holds exactly the frames trained on
    data = load_frames(tmp / "demos.npz")
    assert data.n_frames == info["frames"]
    np.testing.assert_allclose(np.asarray(b.norm.actions.q99),
                               np.quantile(np.asarray(data.actions, np.float64), 0.99, 0), rtol=1e-9, atol=1e-9)


def test_loss_goes_down(first_run):
    _, out = first_run
    rows = [json.loads(l) for l in (out / "loss_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [5, 10, 15, 20, 25, 30, 35, 40]
    assert np.mean([r["loss"] for r in rows[-2:]]) < 0.8 * np.mean([r["loss"] for r in rows[:2]])
    assert all(np.isfinite(r["grad_norm"]) for r in rows)


def test_resume_continues_from_checkpoint(first_run):
    tmp, out = first_run
    before = load_params(out / "params")
    out2 = run(_args(tmp, 50), echo=lambda s: None)  # demos come from the cache
    info = json.loads((out2 / "run_info.json").read_text())
    assert info["resumed_from"] == 40 and info["steps"] == 50 and info["demo_stats"] == "from cache"
    rows = [json.loads(l) for l in (out2 / "loss_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows][-3:] == [40, 45, 50]
    after = load_params(out2 / "params")
    diff = max(float(np.abs(a - b).max()) for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after)))
    assert diff > 0


def test_time_budget_stops_saves_and_exports(first_run):
    tmp, _ = first_run
    args = _args(tmp, 40)
    cfg = args.train.__class__(**{**args.train.__dict__, "out_dir": str(tmp / "budget"), "time_budget_s": 1e-9})
    out = run(args.__class__(**{**args.__dict__, "train": cfg}), echo=lambda s: None)
    info = json.loads((out / "run_info.json").read_text())
    # the budget is checked before every step but the first: exactly one step ran
    assert info["stopped_at_time_budget"] is True and info["steps"] == 1 and info["steps_planned"] == 40
    rows = [json.loads(l) for l in (out / "loss_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1]
    assert load_params(out / "params") is not None and (out / "checkpoints").exists()
    with pytest.raises(ValueError, match="time_budget_s"):
        TrainConfig(time_budget_s=0.0)


def test_init_from_starts_at_the_bundle(first_run):
    """A fine-tune with a vanishing learning rate exports (to bf16) the params it started from,
    keeps the bundle's norm stats, and records where it came from."""
    tmp, out = first_run
    args = _args(tmp, 5)
    cfg = args.train.__class__(**{**args.train.__dict__, "out_dir": str(tmp / "ft"), "init_from": str(out),
                                  "optim": OptimConfig(peak_lr=1e-12, warmup_steps=1, end_lr=1e-12)})
    out_ft = run(args.__class__(**{**args.__dict__, "train": cfg}), echo=lambda s: None)
    a, b = load_params(out / "params", dtype=None), load_params(out_ft / "params", dtype=None)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x, np.float32), np.asarray(y, np.float32), rtol=8e-3, atol=1e-6)
    assert (out_ft / "norm_stats.json").read_text() == (out / "norm_stats.json").read_text()
    assert json.loads((out_ft / "train_config.json").read_text())["init_from"] == str(out)


def test_init_from_refuses_other_params(first_run, tmp_path):
    from tempofit_jax.convert.tree import as_flat, unflatten
    from tempofit_jax.train.checkpoint import export_params
    from tempofit_jax.train.loop import load_init_params, resolve_init_from
    from tempofit_jax.models import pi0

    _, out = first_run
    flat = as_flat(load_params(out / "params"))
    dropped = sorted(flat)[0]
    export_params(unflatten({k: v for k, v in flat.items() if k != dropped}), tmp_path / "params")
    like = pi0.init_params(load_bundle(out).model, jax.random.key(0))
    with pytest.raises(ValueError, match=r"init_from.*missing.*" + dropped.split("/")[-1]):
        load_init_params(resolve_init_from(tmp_path), like)
    with pytest.raises(FileNotFoundError, match="init_from"):
        resolve_init_from(tmp_path / "nowhere")


def test_open_loop_report(first_run):
    """The open-loop check on the run's own demos: per-task figures of the right shapes, and the
    trained params fit the expert better than their random init on the same frames and noise."""
    from tempofit_jax.eval.open_loop import markdown, open_loop_report
    from tempofit_jax.models import pi0

    tmp, out = first_run
    b = load_bundle(out)
    data = load_frames(tmp / "demos.npz")
    rep = open_loop_report(b, data, (TASK,), frames_per_task=12, noise_draws=2)
    rnd = open_loop_report(b, data, (TASK,), params=pi0.init_params(b.model, jax.random.key(0)),
                           frames_per_task=12, noise_draws=2)
    r = rep[TASK]
    assert r["frames"] == 12 and len(r["action_mae"]) == len(r["mean_action_mae"]) == 4
    assert np.isfinite(r["flow_loss"]) and all(np.isfinite(r["action_mae"]))
    assert r["flow_loss"] < rnd[TASK]["flow_loss"]
    assert TASK in markdown(rep)
    with pytest.raises(ValueError, match="replan_every"):
        open_loop_report(b, data, (TASK,), replan_every=0)


def test_takeover_demos(first_run):
    """Learner-first demos: the expert episodes are the ones a run without takeover records, the
    takeover episodes come after them with their own ids, and some of their frames were driven
    by the learner (here a fixed-action learner, so the rollout compiles quickly)."""
    import jax.numpy as jnp

    from tempofit_jax.train.configs import get_config
    from tempofit_jax.train.demos import LearnerTakeover, generate_demos
    from tempofit_jax.train.job import make_envs
    from tempofit_jax.train.text import SuiteTokenizer

    def learner(state, obs):
        n = obs["proprio"].shape[0]
        return jnp.tile(jnp.array([0.6, -0.4, 0.2, 1.0]), (n, 5, 1)), state + 1

    tokenizer = SuiteTokenizer.load(TrainArgs().tokenizer)
    envs = make_envs(tokenizer, get_config("pi05_small_test"), (TASK,), max_steps=15)
    tk = LearnerTakeover(learner, lambda n, key: jnp.zeros((), jnp.int32), 2, replan_every=5, max_frac=1.0)
    both, stats = generate_demos(envs, 2, 2, 0, replan_every=1, only_successful=False, takeover=tk)
    plain, plain_stats = generate_demos(envs, 2, 2, 0, replan_every=1, only_successful=False)
    assert [s.kind for s in stats] == ["expert", "takeover"]
    assert stats[0] == plain_stats[0]
    n = plain.n_frames
    assert both.n_frames == n + stats[1].frames == 4 * 15
    np.testing.assert_array_equal(both.images["base"][:n], plain.images["base"])
    np.testing.assert_array_equal(both.actions[:n], plain.actions)
    assert 0 < stats[1].driven_frames < stats[1].frames
    assert len(np.unique(both.episode_end)) == 4
    # while the learner drives, the hand follows its constant action: the proprio's x rises
    # by 0.6 * max_delta per step at first (then the expert takes over)
    dx = np.diff(both.state[n:n + 15, 0])
    assert dx[0] > 0.005
    with pytest.raises(ValueError, match="episodes_per_task must be >= 1"):
        LearnerTakeover(learner, lambda n, key: 0, 0)


def test_takeover_learner_from_a_bundle(first_run):
    """The learner of ``DataConfig.takeover_policy`` / ``init_from``: the bundle's params in a
    memoryless policy that acts on env observations, checked against the envs; bad set-ups are
    refused by name."""
    from tempofit_jax.train.configs import get_config
    from tempofit_jax.train.job import learner_takeover, make_envs
    from tempofit_jax.train.text import SuiteTokenizer

    _, out = first_run
    data = DataConfig(tasks=(TASK,), image_size=32, replan_every=1, takeover_episodes_per_task=3,
                      takeover_max_frac=0.25, takeover_replan_every=2)
    cfg = TrainConfig(model="pi05_small_test", init_from=str(out), data=data)
    tokenizer = SuiteTokenizer.load(TrainArgs().tokenizer)
    envs = make_envs(tokenizer, get_config("pi05_small_test"), (TASK,), max_steps=15)
    tk = learner_takeover(cfg, envs, echo=lambda s: None)
    assert (tk.episodes_per_task, tk.replan_every, tk.max_frac) == (3, 2, 0.25)
    assert tk.for_env(envs[TASK]).max_switch == 4  # round(0.25 * 15)
    env = envs[TASK]
    obs = jax.vmap(env.reset)(jax.random.split(jax.random.key(1), 2)).obs
    state = tk.init_state(2, jax.random.key(2))
    b = load_bundle(out)
    for x, y in zip(jax.tree.leaves(state[0]), jax.tree.leaves(b.params)):  # the bundle's params
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert not np.asarray(state[2]).any()  # memory never wiped: memoryless by config
    chunk, _ = tk.policy_fn(state, obs)
    assert chunk.shape == (2, b.model.action_horizon, 4) and np.all(np.isfinite(np.asarray(chunk)))

    with pytest.raises(ValueError, match="needs a learner"):
        learner_takeover(TrainConfig(model="pi05_small_test", data=data), envs)
    h = b.model.action_horizon  # the learner's hold commitment reaches its Takeover; N <= its horizon
    committed = dataclasses.replace(cfg, data=dataclasses.replace(data, takeover_hold_commit=h - h % 2))
    assert learner_takeover(committed, envs, echo=lambda s: None).for_env(env).hold_commit.steps == h - h % 2
    too_long = dataclasses.replace(cfg, data=dataclasses.replace(data, takeover_hold_commit=h + 2 - h % 2))
    with pytest.raises(ValueError, match=f"DataConfig.takeover_hold_commit must be at most {h}"):
        learner_takeover(too_long, envs)
    envs64 = make_envs(tokenizer, get_config("pi05_small"), (TASK,), max_steps=15)
    with pytest.raises(ValueError, match="takes 32 px images"):
        learner_takeover(cfg, envs64)
    with pytest.raises(ValueError, match="needs replan_every=1"):
        DataConfig(takeover_episodes_per_task=4)


def test_bfloat16_compute_loss_and_grads(first_run):
    """``TrainConfig.compute_dtype="bfloat16"``: the loss on the same frames, noise and params is
    the float32 one to bf16 precision; the grads stay float32 (params and optimizer are) and
    point the same way."""
    import dataclasses

    from tempofit_jax.train.loop import make_loss_fn, make_sampler

    tmp, out = first_run
    b = load_bundle(out)
    data = jax.device_put(load_frames(tmp / "demos.npz"))
    cfg32 = b.model
    cfg16 = dataclasses.replace(cfg32, dtype="bfloat16")
    key = jax.random.key(3)
    batch = make_sampler(8, cfg32.action_horizon)(data, key, 0)
    l32, g32 = jax.jit(jax.value_and_grad(make_loss_fn(cfg32, b.adapter)))(b.params, key, batch)
    l16, g16 = jax.jit(jax.value_and_grad(make_loss_fn(cfg16, b.adapter)))(b.params, key, batch)
    assert l16.dtype == jnp.float32 and float(l32) > 0
    assert abs(float(l16) - float(l32)) <= 0.03 * float(l32)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(g16))
    a, c = (np.concatenate([np.ravel(x) for x in jax.tree.leaves(g)]) for g in (g32, g16))
    assert np.all(np.isfinite(c))
    assert float(a @ c / (np.linalg.norm(a) * np.linalg.norm(c))) > 0.98
    with pytest.raises(ValueError, match="compute_dtype"):
        TrainConfig(compute_dtype="float16")


def test_bundle_env_defaults_follow_the_training_data(first_run, tmp_path):
    """A run trained on supersampled images records it; its bundle builds envs that render the
    same way, a learner of it refuses envs that do not; runs without the field get {}."""
    import shutil

    from tempofit_jax.train.configs import get_config
    from tempofit_jax.train.job import learner_takeover, make_envs
    from tempofit_jax.train.text import SuiteTokenizer

    _, out = first_run
    assert load_bundle(out).env_defaults == {"supersample": 1}
    ss = tmp_path / "ss"
    shutil.copytree(out, ss, ignore=shutil.ignore_patterns("checkpoints"))
    tc = json.loads((ss / "train_config.json").read_text())
    tc["data"]["supersample"] = 2
    (ss / "train_config.json").write_text(json.dumps(tc))
    b = load_bundle(ss)
    assert b.env_defaults == {"supersample": 2}
    assert b.env_config(TASK).supersample == 2 and b.env_config(TASK, supersample=1).supersample == 1
    del tc["data"]["supersample"]  # a run from before the field
    (ss / "train_config.json").write_text(json.dumps(tc))
    assert load_bundle(ss).env_defaults == {} and load_bundle(ss).env_config(TASK).supersample == 1
    data = DataConfig(tasks=(TASK,), image_size=32, replan_every=1, takeover_episodes_per_task=2, supersample=2)
    tokenizer = SuiteTokenizer.load(TrainArgs().tokenizer)
    envs = make_envs(tokenizer, get_config("pi05_small_test"), (TASK,), supersample=2)
    with pytest.raises(ValueError, match="trained on supersample=1"):
        learner_takeover(TrainConfig(model="pi05_small_test", init_from=str(out), data=data), envs)
    with pytest.raises(ValueError, match="DataConfig.supersample"):
        DataConfig(supersample=8)


def test_train_step_compiled_during_the_demos(first_run):
    """``prepare_training`` before any frame exists (a fine-tune: the norm stats come from the
    ``init_from`` bundle), the step compiled in a background thread: the run is the one the
    lazily compiled step gives, loss for loss and param for param. The env's ``FrameSpec`` is
    that of its demo frames; a prep for other frames is refused, a failed compile falls back."""
    from concurrent.futures import Future

    from tempofit_jax.train.configs import get_config
    from tempofit_jax.train.job import make_envs
    from tempofit_jax.train.loop import FrameSpec, prepare_training, train
    from tempofit_jax.train.text import SuiteTokenizer

    tmp, out = first_run
    data = load_frames(tmp / "demos.npz")
    tokenizer = SuiteTokenizer.load(TrainArgs().tokenizer)
    envs = make_envs(tokenizer, get_config("pi05_small_test"), (TASK,), max_steps=15)
    spec = FrameSpec.of_env(envs[TASK])
    assert spec == FrameSpec.of(data)
    base = _args(tmp, 6).train

    def cfg(name):
        return dataclasses.replace(base, out_dir=str(tmp / name), init_from=str(out), log_every=1)

    lazy = train(cfg("lazy"), data, tokenizer, progress=False)
    prep = prepare_training(cfg("early"), tokenizer, spec).compile_async()
    assert (tmp / "early" / "norm_stats.json").read_text() == (out / "norm_stats.json").read_text()
    early = train(cfg("early"), data, tokenizer, progress=False, prep=prep)
    assert json.loads((early / "run_info.json").read_text())["train_step_precompiled"] is True
    assert json.loads((lazy / "run_info.json").read_text())["train_step_precompiled"] is False
    rows = [[json.loads(l)["loss"] for l in (d / "loss_log.jsonl").read_text().splitlines()] for d in (lazy, early)]
    assert len(rows[0]) == 6 and rows[0] == rows[1]
    for x, y in zip(jax.tree.leaves(load_params(lazy / "params")), jax.tree.leaves(load_params(early / "params"))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))

    # the job does the same when it simulates the demos itself (here: no demo cache)
    args = _args(tmp, 6)
    job = run(dataclasses.replace(args, train=cfg("job"), demo_cache=None), echo=lambda s: None)
    info = json.loads((job / "run_info.json").read_text())
    assert info["train_step_precompiled"] is True and info["demo_stats"] != "from cache"

    other = dataclasses.replace(spec, token_len=spec.token_len + 1)
    with pytest.raises(ValueError, match="prep= was prepared for other frames"):
        train(cfg("other"), data, tokenizer, progress=False, prep=prepare_training(cfg("other"), tokenizer, other))
    broken = prepare_training(cfg("broken"), tokenizer, spec)
    broken.future = Future()
    broken.future.set_exception(RuntimeError("no compiler today"))
    info = json.loads((train(cfg("broken"), data, tokenizer, progress=False, prep=broken) / "run_info.json").read_text())
    assert info["train_step_precompiled"] is False and "no compiler today" in info["precompile_error"]
    with pytest.raises(ValueError, match="no norm stats before the demos"):
        prepare_training(dataclasses.replace(base, out_dir=str(tmp / "fresh")), tokenizer, spec)


def test_extra_demos_aggregate_earlier_rounds(first_run, tmp_path):
    """``TrainArgs.extra_demos`` trains on this run's demos plus earlier caches (DAgger's dataset
    aggregation): the frames add up, the run records its sources, the own cache keeps only this
    run's demos; a cache of another layout, task list or tokenizer is refused by name."""
    from tempofit_jax.train.configs import get_config
    from tempofit_jax.train.job import load_extra_demos, make_envs, save_frames
    from tempofit_jax.train.loop import FrameSpec
    from tempofit_jax.train.text import SuiteTokenizer

    tmp, _ = first_run
    cache = tmp / "demos.npz"
    own = load_frames(cache)
    args = _args(tmp, 3)
    job = run(dataclasses.replace(args, train=dataclasses.replace(args.train, out_dir=str(tmp_path / "agg")),
                                  extra_demos=(cache, cache)), echo=lambda s: None)
    info = json.loads((job / "run_info.json").read_text())
    assert info["frames"] == 3 * own.n_frames and info["own_frames"] == own.n_frames
    assert info["episodes"] == 3 * int(np.unique(np.asarray(own.episode_end)).size)
    assert [r["frames"] for r in info["extra_demos"]] == [own.n_frames] * 2
    assert info["extra_demos"][0]["path"] == str(cache)
    assert load_frames(cache).n_frames == own.n_frames  # the run's own cache is not rewritten with the extras

    tokenizer = SuiteTokenizer.load(TrainArgs().tokenizer)
    envs = make_envs(tokenizer, get_config("pi05_small_test"), (TASK,), max_steps=15)
    spec = FrameSpec.of(own)
    assert load_extra_demos([cache], envs, spec)[0].n_frames == own.n_frames

    def bad(name, **change):
        d = dataclasses.replace(own, **change)
        save_frames(d, tmp_path / name, supersample=1)
        return tmp_path / name

    with pytest.raises(ValueError, match="extra_demos.*tokens.npz.*not instructions of 'stove_toggle'"):
        load_extra_demos([bad("tokens.npz", tokens=np.asarray(own.tokens) + 1)], envs, spec)
    with pytest.raises(ValueError, match="extra_demos.*task indices 1..1.*1 tasks"):
        load_extra_demos([bad("task.npz", task=np.ones_like(np.asarray(own.task)))], envs, spec)
    small = {c: np.asarray(im)[:, :16, :16] for c, im in own.images.items()}
    with pytest.raises(ValueError, match="extra_demos.*small.npz holds frames.*image_size=16"):
        load_extra_demos([bad("small.npz", images=small)], envs, spec)
    # the rendering setting is recorded; the image shape alone cannot tell it
    save_frames(own, tmp_path / "ss2.npz", supersample=2)
    with pytest.raises(ValueError, match="extra_demos.*ss2.npz.*supersample=2.*supersample=1"):
        load_extra_demos([tmp_path / "ss2.npz"], envs, spec)
    assert load_frames(tmp_path / "ss2.npz", supersample=2).n_frames == own.n_frames
    with np.load(tmp_path / "ss2.npz") as z:  # a cache from before the setting was recorded reads as 1
        np.savez(tmp_path / "legacy.npz", **{k: z[k] for k in z.files if not k.startswith("meta/")})
    assert load_frames(tmp_path / "legacy.npz", supersample=1).n_frames == own.n_frames
    with pytest.raises(ValueError, match="legacy.npz.*supersample=1.*supersample=2"):
        load_frames(tmp_path / "legacy.npz", supersample=2)
    with pytest.raises(FileNotFoundError, match="extra_demos.*nowhere.npz"):
        load_extra_demos([tmp_path / "nowhere.npz"], envs, spec)
    # the job checks the extra caches before it simulates anything: no demo cache, no run dir
    never = dataclasses.replace(args, train=dataclasses.replace(args.train, out_dir=str(tmp_path / "never")),
                                demo_cache=tmp_path / "never.npz", extra_demos=(cache, tmp_path / "tokens.npz"))
    with pytest.raises(ValueError, match="extra_demos.*tokens.npz"):
        run(never, echo=lambda s: None)
    assert not (tmp_path / "never.npz").exists() and not (tmp_path / "never").exists()
    # nor does it train on its own cache if that was rendered with another setting
    other = dataclasses.replace(args, train=dataclasses.replace(args.train, out_dir=str(tmp_path / "other")),
                                demo_cache=tmp_path / "ss2.npz")
    with pytest.raises(ValueError, match="ss2.npz.*supersample=2.*DataConfig.supersample"):
        run(other, echo=lambda s: None)
    assert not (tmp_path / "other").exists()


def test_demo_counts_fill_whole_batches():
    """Demos run in fixed-shape batches, so a count that is not a whole number of batches is
    refused up front (session 32's round asked for 192 learner-first episodes per task with
    batches of 128 and got 256), naming the field and the counts it could have."""
    from tempofit_jax.train.demos import LearnerTakeover, generate_demos

    ok = DataConfig(episodes_per_task=256, envs_per_batch=128, replan_every=1, takeover_episodes_per_task=96)
    assert (ok.episodes_per_task, ok.takeover_episodes_per_task) == (256, 96)  # 96 < 128: one batch of 96
    assert DataConfig(episodes_per_task=5, envs_per_batch=5).episodes_per_task == 5
    with pytest.raises(ValueError, match=r"DataConfig.takeover_episodes_per_task=192 .*envs_per_batch=128.*"
                                         r"256 episodes would be simulated; ask for 128 or 256"):
        DataConfig(episodes_per_task=128, envs_per_batch=128, replan_every=1, takeover_episodes_per_task=192)
    with pytest.raises(ValueError, match=r"DataConfig.episodes_per_task=100 .*envs_per_batch=48.*ask for 96 or 144"):
        DataConfig(episodes_per_task=100)
    with pytest.raises(ValueError, match=r"generate_demos: episodes_per_task=3 .*envs_per_batch=2"):
        generate_demos({}, 3, 2, 0)  # refused before any env is touched
    tk = LearnerTakeover(policy_fn=None, init_state=None, episodes_per_task=5, replan_every=2, max_frac=0.5)
    with pytest.raises(ValueError, match=r"generate_demos: takeover.episodes_per_task=5 .*envs_per_batch=4"):
        generate_demos({}, 4, 4, 0, takeover=tk)
