"""Building the pieces of a run: environment, episodes, decorruptors, the wrapped agent."""

from __future__ import annotations

import importlib
import inspect
from typing import Any

from evaluation.harness.config import UNWRAPPED, EvalConfig
from flowdec.decorruptor import DECORRUPTORS, Decorruptor
from flowdec.errors import ConfigError, RegistryError

#: Modules that register decorruptors when imported (absent ones are skipped).
DECORRUPTOR_MODULES: tuple[str, ...] = (
    "flowdec.baselines.classical",
    "flowdec.filter",
    "flowdec.baselines.dpm",
    "flowdec.baselines",
)


def resolve_path(path: str, what: str) -> Any:
    """``package.module:attr`` -> the attribute (typed error when it cannot be imported)."""
    module_name, sep, attr = path.partition(":")
    if not sep or not module_name or not attr:
        raise ConfigError(f"{what} must be an import path 'package.module:attr', got {path!r}")
    try:
        return getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as err:
        raise ConfigError(f"cannot import {what} {path!r}: {err}") from err


def _takes_named(fn: Any, name: str) -> bool:
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False
    p = params.get(name)
    return p is not None and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)


def load_builtin_decorruptors() -> list[str]:
    """Import the modules that register decorruptors; return the registered names."""
    for module in DECORRUPTOR_MODULES:
        try:
            importlib.import_module(module)
        except ImportError:
            continue
    return DECORRUPTORS.names()


def build_decorruptor(name: str, config: EvalConfig) -> Decorruptor:
    """A decorruptor by registered name or import path, with ``config.decorruptor_kwargs[name]``.

    ``name#label`` builds ``name`` under another arm name, so one decorruptor can run with two
    settings (e.g. ``flowdec#5steps`` with ``decorruptor_kwargs={"flowdec#5steps": {"steps": 5}}``).
    ``config.device`` is passed when the factory names a ``device`` parameter and the kwargs do
    not set it; factories taking ``**overrides`` (FlowDec's) get it from their kwargs
    (``--decorruptor-arg flowdec.device=cuda``).
    """
    if name == UNWRAPPED:
        raise ConfigError("the unwrapped arm has no decorruptor")
    base = name.split("#", 1)[0]
    if ":" not in base and base not in DECORRUPTORS:
        load_builtin_decorruptors()  # imports torch: only when the name is not known yet
    factory = DECORRUPTORS.resolve(base)
    kwargs = dict(config.decorruptor_kwargs.get(name, {}))
    if "device" not in kwargs and _takes_named(factory, "device"):
        kwargs["device"] = config.device
    try:
        dec = factory(**kwargs)
    except (OSError, FileNotFoundError) as err:
        raise ConfigError(f"decorruptor {name!r} could not be built: {err}") from err
    if not isinstance(dec, Decorruptor):
        raise ConfigError(
            f"decorruptor {name!r} built a {type(dec).__name__}, not a flowdec.Decorruptor"
        )
    return dec


def decorruptor_available(name: str, config: EvalConfig) -> tuple[bool, str]:
    """(True, "") if ``name`` builds, else (False, why) -- used by the demo to fall back."""
    if name == UNWRAPPED:
        return True, ""
    try:
        build_decorruptor(name, config)
    except (ConfigError, RegistryError, ImportError) as err:
        return False, str(err)
    except Exception as err:  # a checkpoint that fails to load for any reason
        return False, f"{type(err).__name__}: {err}"
    return True, ""


def build_env(config: EvalConfig) -> Any:
    """The environment of ``config.env`` with the run's frame size, turn unit and step cap."""
    cls = resolve_path(config.env, "env")
    kwargs: dict[str, Any] = {"frame_size": config.frame_size, "turn_unit": config.turn_unit}
    if config.max_steps is not None:
        kwargs["max_steps"] = config.max_steps
    return cls(**kwargs)


def load_run_episodes(config: EvalConfig) -> list[Any]:
    """The run's episode list (the longest prefix any arm needs), in a fixed order."""
    wanted = None
    if config.num_episodes is not None:
        wanted = max(config.num_episodes, config.clean_num_episodes or 0)
    if config.episodes_file is not None:
        load = resolve_path("evaluation.world:load_episodes", "episode loader")
        episodes = list(load(config.episodes_file))
        return episodes[:wanted] if wanted is not None else episodes
    source = resolve_path(config.episode_source, "episode_source")
    episodes = list(source(config.split, None))
    if not episodes:
        raise ConfigError(f"no episodes from {config.episode_source} for split {config.split!r}")
    return episodes[:wanted] if wanted is not None else episodes


def wrap_agent(agent: Any, decorruptor: Decorruptor, turn_unit: int) -> Any:
    """The agent with ``decorruptor`` in its observation path (``adapters.navid.NaVidAdapter``,
    fail-open: a decorruptor error passes the raw frame and is counted)."""
    from adapters.navid import NaVidAdapter

    return NaVidAdapter(agent, decorruptor, turn_unit=turn_unit, strict=False)
