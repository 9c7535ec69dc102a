"""FlowDec: a plug-in temporal conditional flow decorruptor for LM-based VLN-CE agents.

Public API (everything else is an implementation detail):

- :class:`AtomicAction` -- simulator steps with their motion.
- :func:`parse_action`, :class:`ParsedAction` -- LLM action text to atomic actions.
- :class:`Decorruptor`, :class:`IdentityDecorruptor` -- the decorruptor interface;
  :class:`MultiStreamDecorruptor` -- one that cleans several streams in one call (FlowDec, Dec-DPM).
- :func:`install`, :func:`observe` -- one call to put a decorruptor in an agent's observation path.
- :class:`FlowDec`, :class:`FlowDecConfig` -- the model (``FlowDec.from_pretrained()`` loads the
  shipped default); :class:`ActionCentroids` (eq. 11); :class:`LatentCodec` (any diffusers
  AutoencoderKL). These import torch, so they load on first use.
- Errors: :class:`FlowDecError` (the base of every user-facing failure), :class:`FrameError`,
  :class:`ActionError`, :class:`ActionParseError`, :class:`CheckpointError`,
  :class:`ConfigError`, :class:`RegistryError`, :class:`DecorruptorError`.
"""

from flowdec.actions import AtomicAction
from flowdec.decorruptor import (
    Decorruptor,
    IdentityDecorruptor,
    MultiStreamDecorruptor,
    check_frame,
)
from flowdec.errors import (
    ActionError,
    ActionParseError,
    CheckpointError,
    ConfigError,
    DecorruptorError,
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

#: Public names that import torch, loaded on first access (``import flowdec`` stays light).
_LAZY = {
    "FlowDec": "flowdec.filter",
    "FlowDecConfig": "flowdec.filter",
    "ActionCentroids": "flowdec.centroids",
    "LatentCodec": "flowdec.codec",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'flowdec' has no attribute {name!r}")


__all__ = [
    "ActionCentroids",
    "ActionCommand",
    "ActionError",
    "ActionParseError",
    "AtomicAction",
    "CheckpointError",
    "ConfigError",
    "Decorruptor",
    "DecorruptorError",
    "FlowDec",
    "FlowDecConfig",
    "FlowDecError",
    "FrameError",
    "IdentityDecorruptor",
    "LatentCodec",
    "MultiStreamDecorruptor",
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
