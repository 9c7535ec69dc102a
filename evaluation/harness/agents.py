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

import numpy as np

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
    module = importlib.import_module("policies.oracle_text")
    factory = (
        getattr(module, "OracleTextAgent", None)
        or getattr(module, "make_oracle_agent", None)
        or getattr(module, "OracleTextPolicy", None)
    )
    if factory is None:
        raise RegistryError("policies.oracle_text has no OracleTextAgent / OracleTextPolicy")
    agent = call_with_accepted(factory, env, turn_unit=turn_unit, seed=seed, **kwargs)
    if not callable(getattr(agent, "act", None)) and callable(getattr(agent, "next_text", None)):
        text_agent = _import("policies.text_policies", "TextAgent", "oracle-text")
        agent = text_agent(agent, turn_unit=turn_unit)
    return agent


def _seeded_lm_agent_class() -> type:
    base = _import("policies.lm_agent", "LMNavAgent", "lm-agent")

    class SeededLMNavAgent(base):  # type: ignore[misc, valid-type]
        """LMNavAgent whose fallback draws restart from a per-episode seed."""

        def seed(self, seed: int) -> None:
            self._rng = np.random.default_rng(seed)

        @property
        def num_unparsable(self) -> int:
            return int(self.stats["parse_failures"])

    return SeededLMNavAgent


@AGENTS.register("lm-agent")
def lm_agent(
    env: Any,
    turn_unit: int = 15,
    seed: int = 0,
    checkpoint: str | None = None,
    device: str | None = None,
    on_parse_error: str = "forward",
    stop_margin: float | None = None,
) -> Any:
    """The learned LM agent (frames + instruction -> NaVid text), from its shipped checkpoint
    (``policies/pretrained/lm-agent``) or ``checkpoint=<folder>``; ``stop_margin`` as in
    :class:`policies.lm_agent.LMNavAgent`."""
    cls = _seeded_lm_agent_class()
    agent = cls.from_pretrained(
        checkpoint,
        device=device,
        on_parse_error=on_parse_error,
        seed=seed,
        stop_margin=stop_margin,
    )
    unit = getattr(agent.config, "turn_unit", turn_unit)
    if unit != turn_unit:
        raise ConfigError(
            f"the LM agent's checkpoint turns {unit} degrees but the run uses turn_unit="
            f"{turn_unit}; run with --turn-unit {unit}"
        )
    return agent


def _text_agent_class() -> type:
    base = _import("policies.text_policies", "TextAgent", "text agent")

    class SeededTextAgent(base):  # type: ignore[misc, valid-type]
        """TextAgent that rebuilds its policy from a per-episode seed."""

        def __init__(self, make_policy: Callable[[int], Any], seed: int, **kwargs: Any):
            self._make_policy = make_policy
            super().__init__(make_policy(seed), **kwargs)

        def seed(self, seed: int) -> None:
            self.policy = self._make_policy(seed)

        @property
        def num_unparsable(self) -> int:
            return int(self.num_parse_failures)

    return SeededTextAgent


@AGENTS.register("random-text")
def random_text(env: Any, turn_unit: int = 15, seed: int = 0, **kwargs: Any) -> Any:
    """Random NaVid-dialect text (the lower bound); kwargs go to RandomTextPolicy."""
    policy = _import("policies.text_policies", "RandomTextPolicy", "random-text")

    def make(s: int) -> Any:
        return policy(seed=s, turn_unit=turn_unit, **kwargs)

    return _text_agent_class()(make, seed, turn_unit=turn_unit)


@AGENTS.register("scripted")
def scripted(
    env: Any,
    turn_unit: int = 15,
    seed: int = 0,
    texts: tuple[str, ...] = ("The next action is move forward 75 cm",),
    then: str = "The next action is stop.",
) -> Any:
    """A fixed script of NaVid-dialect answers (``texts=[...]``, then ``then`` forever)."""
    policy = _import("policies.text_policies", "ScriptedTextPolicy", "scripted")

    def make(s: int) -> Any:
        return policy(list(texts), then=then)

    return _text_agent_class()(make, seed, turn_unit=turn_unit)


def _takes_env(factory: Callable[..., Any]) -> bool:
    """Whether ``factory`` takes the env: a parameter named ``env``, or a first positional one
    without a default."""
    try:
        params = list(inspect.signature(factory).parameters.values())
    except (TypeError, ValueError):
        return True
    if any(p.name == "env" for p in params):
        return True
    positional = [p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    return (
        bool(positional)
        and positional[0].default is inspect.Parameter.empty
        and (positional[0].name not in ("turn_unit", "seed"))
    )


def build_agent(
    name: str, env: Any, turn_unit: int, seed: int, kwargs: dict[str, Any] | None = None
) -> Any:
    """Build the agent ``name`` (registered name or import path) and check its interface."""
    factory = AGENTS.resolve(name)
    kwargs = dict(kwargs or {})
    if _takes_env(factory):
        agent = call_with_accepted(factory, env, turn_unit=turn_unit, seed=seed, **kwargs)
    else:  # e.g. a NaVid-style class built from its own keywords only
        agent = call_with_accepted(factory, turn_unit=turn_unit, seed=seed, **kwargs)
    for method in ("reset", "act"):
        if not callable(getattr(agent, method, None)):
            raise ConfigError(
                f"agent {name!r} built a {type(agent).__name__} without {method}(); an agent needs "
                "reset() and act(observations, info, episode_id) -> {'action': int}"
            )
    return agent
