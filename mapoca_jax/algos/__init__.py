"""Algorithms: each module holds one critic, its targets and its loss.

``make(name, env, config)`` returns a :class:`common.Algorithm` for the shared
trainer; ``names()`` lists the choices.

Each algorithm is one module with its critic, targets and loss (equations in
its docstring): ``mapoca``, ``mapoca_absorbing`` (``absorbing.py``), ``coma``,
``ippo``, ``mappo``. The interface is :class:`common.Algorithm`.
"""

from __future__ import annotations

from typing import Any

from mapoca_jax.algos import absorbing, coma, common, ippo, mapoca, mappo

_MAKERS = {
    "mapoca": lambda env, c: mapoca.make(
        env.num_actions, env.num_agents, c.hidden, c.layers, c.heads, c.init
    ),
    "mapoca_absorbing": lambda env, c: absorbing.make(
        env.num_actions, env.num_agents, c.hidden, c.layers, c.heads, c.init
    ),
    "coma": lambda env, c: coma.make(env.num_actions, c.hidden, c.layers, c.init),
    "ippo": lambda env, c: ippo.make(c.hidden, c.layers, c.init),
    "mappo": lambda env, c: mappo.make(c.hidden, c.layers, c.init),
}


def names() -> list[str]:
    return sorted(_MAKERS)


def make(name: str, env: Any, config: Any) -> common.Algorithm:
    if name not in _MAKERS:
        raise ValueError(f"unknown algorithm {name!r}; choose one of: {', '.join(names())}")
    return _MAKERS[name](env, config)
