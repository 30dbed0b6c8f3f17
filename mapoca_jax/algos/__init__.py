"""Algorithms: each module holds one critic, its targets and its loss.

``make(name, env, config)`` returns a :class:`common.Algorithm` for the shared
trainer; ``names()`` lists the choices.
"""

from __future__ import annotations

from typing import Any

from mapoca_jax.algos import common, mapoca

_MAKERS = {
    "mapoca": lambda env, c: mapoca.make(env.num_actions, env.num_agents, c.hidden, c.layers, c.heads),
}


def names() -> list[str]:
    return sorted(_MAKERS)


def make(name: str, env: Any, config: Any) -> common.Algorithm:
    if name not in _MAKERS:
        raise ValueError(f"unknown algorithm {name!r}; choose one of: {', '.join(names())}")
    return _MAKERS[name](env, config)
