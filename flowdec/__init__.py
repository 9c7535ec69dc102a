"""FlowDec: a plug-in temporal conditional flow decorruptor for LM-based VLN-CE agents.

Public API (everything else is an implementation detail):

- :class:`AtomicAction` -- simulator steps with their motion.
- :func:`parse_action`, :class:`ParsedAction` -- LLM action text to atomic actions.
- :class:`Decorruptor`, :class:`IdentityDecorruptor` -- the decorruptor interface.
- :func:`install`, :func:`observe` -- one call to put a decorruptor in an agent's observation path.
- Errors: :class:`FlowDecError`, :class:`FrameError`, :class:`ActionParseError`,
  :class:`CheckpointError`, :class:`ConfigError`, :class:`RegistryError`.
"""

from flowdec.actions import AtomicAction
from flowdec.decorruptor import Decorruptor, IdentityDecorruptor, check_frame
from flowdec.errors import (
    ActionParseError,
    CheckpointError,
    ConfigError,
    FlowDecError,
    FrameError,
    RegistryError,
)
from flowdec.hookspecs import hookimpl
from flowdec.parser import ActionCommand, ParsedAction, parse_action
from flowdec.plugins import (
    end_episode,
    get_plugin_manager,
    install,
    new_plugin_manager,
    observe,
    start_episode,
    uninstall,
)

__version__ = "0.1.0"

__all__ = [
    "ActionCommand",
    "ActionParseError",
    "AtomicAction",
    "CheckpointError",
    "ConfigError",
    "Decorruptor",
    "FlowDecError",
    "FrameError",
    "IdentityDecorruptor",
    "ParsedAction",
    "RegistryError",
    "check_frame",
    "end_episode",
    "get_plugin_manager",
    "hookimpl",
    "install",
    "new_plugin_manager",
    "observe",
    "parse_action",
    "start_episode",
    "uninstall",
]
