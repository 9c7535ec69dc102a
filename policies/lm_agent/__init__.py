"""A small NaVid-style LM navigation agent: frames -> visual tokens -> GPT-2 -> action text.

Public API: :class:`LMAgentConfig`, :class:`LMNavModel`, :class:`LMNavAgent`,
:func:`build_tokenizer`, :func:`save_checkpoint`, :func:`load_checkpoint`.
Training: ``python -m policies.lm_agent.train --help``.
"""

from policies.lm_agent.agent import LMNavAgent
from policies.lm_agent.checkpoint import load_checkpoint, save_checkpoint
from policies.lm_agent.config import LMAgentConfig
from policies.lm_agent.model import LMNavModel
from policies.lm_agent.tokenizer import build_tokenizer

__all__ = [
    "LMAgentConfig",
    "LMNavAgent",
    "LMNavModel",
    "build_tokenizer",
    "load_checkpoint",
    "save_checkpoint",
]
