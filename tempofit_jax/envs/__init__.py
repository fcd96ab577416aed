"""MJX task suite: scenes, physics, tasks, scripted experts, demos and batched rollouts.

    env = make_env(EnvConfig(task="two_drawers", image_size=64))
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(rng, B))
    state = jax.jit(jax.vmap(env.step))(state, actions)      # actions [B, 4]
"""

from tempofit_jax.envs.config import TASK_NAMES, EnvConfig
from tempofit_jax.envs.core import ACTION_DIM, CAMERAS, PROPRIO_DIM, Env, EnvState
from tempofit_jax.envs.tasks import TASKS


def make_env(config: EnvConfig, *, tokenizer=None, renderer_factory=None) -> Env:
    """The task named by ``config.task`` bound to ``config``."""
    return Env(TASKS[config.task](), config, tokenizer=tokenizer, renderer_factory=renderer_factory)


__all__ = ["ACTION_DIM", "CAMERAS", "PROPRIO_DIM", "TASK_NAMES", "Env", "EnvConfig", "EnvState",
           "TASKS", "make_env"]
