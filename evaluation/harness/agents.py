"""Agents the harness can run, by registered name or import path ``package.module:factory``.

An agent factory is called as ``factory(env, turn_unit=..., seed=..., **agent_kwargs)`` and returns
a NaVid-style agent: ``reset()`` and ``act(observations, info, episode_id) -> {"action": int}``
(habitat ids: STOP=0, MOVE_FORWARD=1, TURN_LEFT=2, TURN_RIGHT=3). ``observations`` holds only
``"rgb"`` (the possibly corrupted, possibly decorrupted frame) and ``"instruction"``; privileged
agents (the oracle) get the environment itself from the factory.

Optional duck-typed extras the harness uses when present:

- ``agent.seed(int)``: called before every episode with a seed derived from the episode key, so
  results do not depend on which worker ran which episode or in what order.
- unparsable outputs: the ``act`` result's ``"unparsable": True`` / ``"parse_error"`` entry, or a
  growing counter attribute ``num_unparsable`` (or ``unparsable_count``) on the agent.

A class with that signature can be named directly (``mypkg.agents:MyAgent``): it is called with
the same keywords it accepts.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable
from typing import Any

from flowdec.errors import ConfigError, RegistryError
from flowdec.registry import Registry

AgentFactory = Callable[..., Any]

#: Agent factories by name; also resolves ``package.module:attr``.
AGENTS: Registry[AgentFactory] = Registry("agent")


def call_with_accepted(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """Call ``fn`` with the keyword arguments its signature accepts (all of them if it takes
    ``**kwargs``); the others are dropped."""
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return fn(*args, **kwargs)
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return fn(*args, **kwargs)
    return fn(*args, **{k: v for k, v in kwargs.items() if k in params})


def _import(module: str, attr: str, what: str) -> Any:
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as err:
        raise RegistryError(f"agent {what!r} is not available ({module}.{attr}: {err})") from err


@AGENTS.register("oracle-text")
def oracle_text(env: Any, turn_unit: int = 15, seed: int = 0, **kwargs: Any) -> Any:
    """The privileged upper bound: the oracle's shortest-path actions as NaVid text."""
    cls = _import("policies.oracle_text", "OracleTextPolicy", "oracle-text")
    return call_with_accepted(cls, env, turn_unit=turn_unit, seed=seed, **kwargs)


@AGENTS.register("lm-agent")
def lm_agent(env: Any, turn_unit: int = 15, seed: int = 0, **kwargs: Any) -> Any:
    """The learned LM agent (frames + instruction -> NaVid text), from its shipped checkpoint
    or ``checkpoint=<folder>``."""
    module = importlib.import_module("policies.lm_agent")
    loader = getattr(module, "load_default_agent", None) or getattr(module, "load_agent", None)
    if loader is None:
        raise RegistryError("policies.lm_agent has no load_default_agent / load_agent")
    return call_with_accepted(loader, turn_unit=turn_unit, seed=seed, **kwargs)


@AGENTS.register("random-text")
def random_text(env: Any, turn_unit: int = 15, seed: int = 0, **kwargs: Any) -> Any:
    """Random NaVid-dialect text (the lower bound)."""
    cls = _import("policies.text_policies", "RandomTextPolicy", "random-text")
    return call_with_accepted(cls, turn_unit=turn_unit, seed=seed, **kwargs)


@AGENTS.register("scripted")
def scripted(env: Any, turn_unit: int = 15, seed: int = 0, **kwargs: Any) -> Any:
    """A fixed script of NaVid-dialect strings (``script=[...]``)."""
    cls = _import("policies.text_policies", "ScriptedTextPolicy", "scripted")
    return call_with_accepted(cls, turn_unit=turn_unit, seed=seed, **kwargs)


def build_agent(
    name: str, env: Any, turn_unit: int, seed: int, kwargs: dict[str, Any] | None = None
) -> Any:
    """Build the agent ``name`` (registered name or import path) and check its interface."""
    factory = AGENTS.resolve(name)
    agent = call_with_accepted(factory, env, turn_unit=turn_unit, seed=seed, **(kwargs or {}))
    for method in ("reset", "act"):
        if not callable(getattr(agent, method, None)):
            raise ConfigError(
                f"agent {name!r} built a {type(agent).__name__} without {method}(); an agent needs "
                "reset() and act(observations, info, episode_id) -> {'action': int}"
            )
    return agent
