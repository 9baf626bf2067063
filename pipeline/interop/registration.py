"""The project's Gymnasium env id, ``dlo_offline_gcrl/DloShape-v0``, registered once.

Contract
--------
:data:`ENV_ID` names :class:`pipeline.interop.env.DloShapeEnv` in Gymnasium's
registry; keyword arguments of ``gymnasium.make`` (``material``, ``goals``,
``max_steps``, ...) go to its constructor. Importing this module registers
the id, so either of

    gymnasium.make("pipeline.interop.registration:dlo_offline_gcrl/DloShape-v0", material="soft")

    import pipeline.interop.registration  # noqa: F401
    gymnasium.make("dlo_offline_gcrl/DloShape-v0", material="soft")

works in a fresh interpreter. Why at import: Gymnasium 1.0.0 dropped the
``gymnasium.envs`` entry-point plugins of 0.26-0.29 (its
``envs/registration.py`` has no ``load_plugin_envs`` any more); its own
convention for third-party envs is registration on import, with the
``"module:EnvId"`` form of ``make`` doing the import (``_find_spec``). The
work is one dict entry, and :func:`register_envs` is idempotent.

Light on purpose (gymnasium only): the entry point is a string, so MuJoCo and
the sim load only when an env is made. A Minari dataset's ``env_spec``
carries the same entry point, so ``recover_environment()`` works without
this module being imported at all.
"""

from __future__ import annotations

import gymnasium as gym

NAMESPACE = "dlo_offline_gcrl"
ENV_ID = f"{NAMESPACE}/DloShape-v0"
ENTRY_POINT = "pipeline.interop.env:DloShapeEnv"


# Policy steps per episode (20 at 2 Hz = 10 s): the env's ``max_steps`` default and the spec's
# ``max_episode_steps``, so that ``env.spec.max_episode_steps`` tells a caller (and Minari's
# recovered env) when episodes truncate.
MAX_EPISODE_STEPS = 20


def register_envs() -> None:
    """Register :data:`ENV_ID` unless it already is (a second call changes nothing).

    ``max_episode_steps`` = :data:`MAX_EPISODE_STEPS`: ``gymnasium.make`` stacks a
    TimeLimit at that step, the same one at which the env truncates itself
    (it does so unwrapped too). For longer episodes pass both:
    ``gym.make(ENV_ID, max_steps=50, max_episode_steps=50)``.
    """
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point=ENTRY_POINT, max_episode_steps=MAX_EPISODE_STEPS)


register_envs()
