"""Hook specifications of FlowDec (pluggy project name ``flowdec``), grouped by lifecycle.

A plugin is any object or module with functions named like these and marked with
:data:`hookimpl`; it need not implement every hook. Third-party plugins are found through the
``flowdec`` entry-point group::

    [project.entry-points.flowdec]
    my-plugin = "my_package.my_module"

Hooks are called with keyword arguments, return new values and never change their arguments.

Order of calls for one episode (see :mod:`flowdec.plugins`)::

    flowdec_episode_start(episode_id)
    flowdec_transform_observation(observation, action=None)      # first frame
    flowdec_action_executed(action, episode_id)                  # each simulator step ...
    flowdec_transform_observation(observation, action)           # ... then the frame it led to
    ...
    flowdec_episode_end(episode_id)
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import pluggy

if TYPE_CHECKING:
    from flowdec.actions import AtomicAction
    from flowdec.parser import DialectParser

PROJECT_NAME = "flowdec"

#: Marks a function as a hook specification (FlowDec's own use).
hookspec = pluggy.HookspecMarker(PROJECT_NAME)
#: Marks a plugin's function as a hook implementation: ``@flowdec.hookimpl``.
hookimpl = pluggy.HookimplMarker(PROJECT_NAME)


# --- registration (when the plugin manager is built) --------------------------------------------


@hookspec
def flowdec_register_dialects() -> Mapping[str, DialectParser]:
    """Register action-text dialects.

    Return a mapping ``name -> parser``, where ``parser(text) -> tuple[ActionCommand, ...]``
    raises :class:`flowdec.ActionParseError` when the text holds no recognisable action.
    Results of all plugins are merged; a name registered twice is a :class:`RegistryError`.
    The built-in dialects (``navid``, ``navila``, ``uninavid``) come from :mod:`flowdec.dialects`.
    """


# --- episode lifecycle ---------------------------------------------------------------------------


@hookspec
def flowdec_episode_start(episode_id: str | None) -> None:
    """A new episode starts; forget any temporal state (a decorruptor calls its ``reset()``).

    :param episode_id: the episode's id if the caller knows it, else None.
    """


@hookspec
def flowdec_episode_end(episode_id: str | None) -> None:
    """The current episode is over (after its last observation).

    :param episode_id: the episode's id if the caller knows it, else None.
    """


# --- per step ------------------------------------------------------------------------------------


@hookspec
def flowdec_action_executed(action: AtomicAction, episode_id: str | None) -> None:
    """The simulator executed one atomic step; called before the observation it led to.

    It gives plugins the agent's temporal context (the same action also reaches
    :func:`flowdec_transform_observation` as ``action`` when exactly one step separates two
    observations).

    :param action: the executed :class:`~flowdec.AtomicAction`.
    :param episode_id: the current episode's id, or None if unknown.
    """


@hookspec
def flowdec_transform_observation(
    observation: Mapping[str, Any], action: AtomicAction | None
) -> Mapping[str, Any] | None:
    """Transform one observation before the agent sees it (chainable).

    Implementations run one after the other, each receiving the previous one's output, in
    pluggy's call order: ``tryfirst`` ones first, then the most recently registered first, then
    ``trylast`` ones. Return a *new* mapping (copy it, e.g. ``{**observation, "rgb": clean}``),
    or None to pass the observation on unchanged; never change the argument (the mapping is
    read-only; do not write into its arrays either).

    :param observation: a read-only mapping with at least ``"rgb"``: an HxWx3 uint8 RGB frame.
    :param action: the :class:`~flowdec.AtomicAction` executed between the previous observation
        and this one; None on the first frame of an episode, or when no single atomic step
        links the two frames (several steps executed unseen).
    """
