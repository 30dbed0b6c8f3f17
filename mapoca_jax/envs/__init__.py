"""Pure-functional multi-agent environments on padded agent slots.

``make(name, **overrides)`` builds one; ``names()`` lists them (the registry,
:mod:`mapoca_jax.envs.registry`, where every task registers itself). See
:mod:`mapoca_jax.envs.core` for the API every environment follows.
``make("jaxmarl:NAME", **kwargs)`` wraps a JaxMARL environment (optional extra,
:mod:`mapoca_jax.envs.jaxmarl_adapter`).
"""

from mapoca_jax.envs import (
    baton_pass,  # noqa: F401  (registers its task)
    dungeon_escape,  # noqa: F401  (registers its tasks)
    push_block,  # noqa: F401  (registers its task)
    simple_spread,  # noqa: F401  (registers its task)
)
from mapoca_jax.envs.core import ActionSpace, Env, TimeStep, Transition
from mapoca_jax.envs.registry import default_params, make, names, register

__all__ = ["ActionSpace", "Env", "TimeStep", "Transition", "default_params", "make", "names", "register"]
