"""Registers our Fetch envs with gymnasium as ``mjx_vcf/Fetch{Reach,Push,PickAndPlace,Slide}-v4``.

Kept apart from :mod:`envs.gym_api` so that ``import envs`` can register the ids for the cost of
importing gymnasium alone (~0.1 s): the env classes (and gymnasium-robotics, whose ``GoalEnv`` they
subclass) load only when ``gymnasium.make`` / ``gymnasium.make_vec`` first builds one, through the
string entry points below. gymnasium 1.x has no plugin entry-point discovery, so registration has to
happen on import of something of ours; ``import envs`` does it (see ``envs/__init__.py``).
"""

from __future__ import annotations

import gymnasium

from envs.tasks import TASKS

NAMESPACE = "mjx_vcf"
"""Namespace of our ids, so they never collide with gymnasium-robotics' own ``Fetch*-v4``."""


def gym_id(task: str) -> str:
    """Our gymnasium id of a task: ``"FetchPush"`` -> ``"mjx_vcf/FetchPush-v4"``."""
    return f"{NAMESPACE}/{TASKS[task].gym_id}"


def register_gymnasium() -> list[str]:
    """Register every task once (idempotent; a second call re-registers nothing) and return the ids.

    Mirrors gymnasium-robotics' own registration: ``max_episode_steps=50`` so ``gymnasium.make``
    adds the same ``TimeLimit`` (the env itself never terminates nor truncates), plus a
    ``vector_entry_point`` so ``gymnasium.make_vec`` builds one jit+vmap batched env instead of a
    ``SyncVectorEnv`` of single envs.
    """
    ids = []
    for name, task in TASKS.items():
        env_id = gym_id(name)
        ids.append(env_id)
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=env_id,
            entry_point="envs.gym_api:FetchGymEnv",
            vector_entry_point="envs.gym_api:FetchVectorEnv",
            max_episode_steps=task.max_episode_steps,
            kwargs={"task": name},
        )
    return ids


register_gymnasium()
