"""NaVid adapter: ``reset()``, ``act(observations, info, episode_id) -> {"action": int}``.

NaVid appends ``observations["rgb"]`` to its history inside ``act`` and caches the encoded
history, so the frame is cleaned before ``act`` is called. A NaVid answer such as "move forward
75 cm" becomes a queue of habitat steps that NaVid pops one per call; the decorruptor receives,
with each frame, the habitat step the previous call returned (the one popped from the queue),
mapped to an :class:`~flowdec.AtomicAction` under the benchmark's turn unit. The adapter does not
parse NaVid's text (NaVid does, and its returned id is what habitat executes). Episode and
unknown-output rules: see :mod:`adapters.habitat`.

Use::

    agent = NaVidAdapter(NaVid_Agent(model_path, result_path), decorruptor, turn_unit=30)
    action = agent.act(observations, info, episode_id)      # as before
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from adapters.habitat import HabitatAgentAdapter


class NaVidAdapter(HabitatAgentAdapter):
    """Wraps a NaVid style agent; same arguments as :class:`~adapters.habitat.HabitatAgentAdapter`.

    A new ``episode_id`` starts a new episode even without ``reset()``.
    """

    def act(self, observations: Mapping[str, Any], info: Any = None, episode_id: Any = None) -> Any:
        """Clean the frame (in a copy of ``observations``), then call ``agent.act``."""
        result = self.agent.act(self._prepare(observations, episode_id), info, episode_id)
        self._after(result)
        return result
