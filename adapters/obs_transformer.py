"""A habitat-baselines style observation transformer (NaVILA's hook), duck-typed, no habitat import.

habitat-baselines applies its ``ObservationTransformer`` list to every *batch* of observations
(one row per environment) after ``envs.step(actions)``. This transformer cleans the RGB rows, one
decorruptor per environment (each has its own episode state), and returns a new batch dict.

Since a transformer sees no actions, the loop tells it what happened, right after ``envs.step``::

    obs_transforms = [FlowDecObservationTransformer(make_decorruptor, turn_unit=15)]
    ...
    outputs = envs.step(actions)
    obs_transforms[0].record_step(actions, dones)      # dones: episode ended, per env
    batch = apply_obs_transforms_batch(batch_obs(observations), obs_transforms)

Rules: the first batch starts an episode in every environment; ``dones[i]`` True means env ``i``'s
next row is a new episode's first frame (action None); an action that is not a habitat action
gives that row ``action=None`` (mid-episode). A batch transformed without ``record_step`` since the
previous one gets ``action=None`` (mid-episode) in every row. Fail-open per row: a row whose
cleaning fails passes through raw (``num_failures``, ``last_error``); ``strict=True`` raises.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch

from adapters._common import DecorruptingAdapter, atomic_from_habitat
from flowdec.actions import AtomicAction, check_turn_unit
from flowdec.decorruptor import DECORRUPTORS, Decorruptor
from flowdec.errors import ConfigError, FrameError


class FlowDecObservationTransformer(torch.nn.Module):
    """Cleans ``batch[rgb_key]`` (N x H x W x 3 uint8, a torch tensor or a numpy array).

    Args:
        decorruptor: a zero-argument factory returning a new :class:`~flowdec.Decorruptor`
            (one is made per environment), or one Decorruptor (batches of one env only).
        turn_unit: the benchmark's turn unit in degrees.
        rgb_key: the batch key of the RGB frames.
        strict: raise instead of passing a raw row through when cleaning fails.

    Attributes:
        num_failures / last_error: over all rows; ``envs``: the per-environment adapters.
    """

    def __init__(
        self,
        decorruptor: Callable[[], Decorruptor] | Decorruptor,
        *,
        turn_unit: int,
        rgb_key: str = "rgb",
        strict: bool = False,
    ):
        super().__init__()
        if not isinstance(decorruptor, Decorruptor) and not callable(decorruptor):
            raise TypeError(f"expected a Decorruptor or a factory, got {decorruptor!r}")
        self._source = decorruptor
        self.turn_unit = check_turn_unit(turn_unit)
        self.rgb_key = rgb_key
        self.strict = bool(strict)
        self.envs: list[DecorruptingAdapter] = []
        self._actions: list[AtomicAction | None] | None = None
        self._starts: list[bool] = []

    @classmethod
    def from_config(cls, config: Any) -> FlowDecObservationTransformer:
        """Build from a config with ``decorruptor`` (a registered name or ``pkg.mod:Class``),
        optional ``decorruptor_kwargs``, ``turn_unit``, ``rgb_key``, ``strict`` (mapping or
        attributes), as habitat-baselines does with its transformers."""

        def get(key: str, default: Any = None) -> Any:
            if isinstance(config, Mapping):
                return config.get(key, default)
            return getattr(config, key, default)

        name = get("decorruptor")
        if not isinstance(name, str):
            raise ConfigError(f"config.decorruptor must be a name or import path, got {name!r}")
        factory = DECORRUPTORS.resolve(name)
        kwargs = dict(get("decorruptor_kwargs", None) or {})
        if get("turn_unit") is None:
            raise ConfigError("config.turn_unit is required (15 for R2R-CE, 30 for RxR-CE)")
        return cls(
            lambda: factory(**kwargs),
            turn_unit=get("turn_unit"),
            rgb_key=get("rgb_key", "rgb"),
            strict=bool(get("strict", False)),
        )

    def transform_observation_space(self, observation_space: Any, **kwargs: Any) -> Any:
        """The space is unchanged: same keys, shapes and dtypes."""
        return observation_space

    @property
    def num_failures(self) -> int:
        return sum(env.num_failures for env in self.envs)

    @property
    def last_error(self) -> BaseException | None:
        errors = [env.last_error for env in self.envs if env.last_error is not None]
        return errors[-1] if errors else None

    def _grow(self, n: int) -> None:
        while len(self.envs) < n:
            if isinstance(self._source, Decorruptor):
                if self.envs:
                    raise ConfigError(
                        f"a batch of {n} environments needs a decorruptor factory, not one instance"
                    )
                decorruptor = self._source
            else:
                decorruptor = self._source()
                if not isinstance(decorruptor, Decorruptor):
                    raise TypeError(f"the factory returned {decorruptor!r}, not a Decorruptor")
            self.envs.append(
                DecorruptingAdapter(decorruptor, strict=self.strict, turn_unit=self.turn_unit)
            )
            self._starts.append(True)

    def record_step(self, actions: Sequence[Any] | Any, dones: Sequence[bool] | Any = None) -> None:
        """What ``envs.step(actions)`` did: one action per env, and which episodes ended.

        Args:
            actions: per environment, a habitat action (id, name, ``{"action": ...}``), an
                :class:`AtomicAction`, or a (N,) / (N, 1) tensor or array of ids.
            dones: per environment, True if its episode ended (its next frame starts a new one);
                habitat-baselines' ``not_done_masks`` inverted.
        """
        if isinstance(actions, (torch.Tensor, np.ndarray)):
            actions = [row for row in np.asarray(torch.as_tensor(actions).cpu()).reshape(-1)]
        self._actions = [atomic_from_habitat(a, self.turn_unit) for a in actions]
        n = len(self._actions)
        if dones is not None:
            flags = [bool(d) for d in np.asarray(torch.as_tensor(dones).cpu()).reshape(-1)]
            if len(flags) != n:
                raise ConfigError(f"{n} actions but {len(flags)} done flags")
            self._grow(n)
            for i, done in enumerate(flags):
                self._starts[i] = self._starts[i] or done

    def forward(self, observations: Mapping[str, Any]) -> dict[str, Any]:
        """A new batch dict with ``rgb_key`` cleaned row by row (same type, dtype and device)."""
        if self.rgb_key not in observations:
            raise FrameError(f"batch has no {self.rgb_key!r} key; keys: {sorted(observations)}")
        rgb = observations[self.rgb_key]
        is_tensor = isinstance(rgb, torch.Tensor)
        frames = rgb.detach().cpu().numpy() if is_tensor else np.asarray(rgb)
        if frames.ndim != 4:
            raise FrameError(f"batch[{self.rgb_key!r}] must be N x H x W x 3, got {frames.shape}")
        n = frames.shape[0]
        self._grow(n)
        actions = self._actions if self._actions is not None else [None] * n
        if len(actions) != n:
            raise ConfigError(f"record_step got {len(actions)} actions for a batch of {n}")
        out = np.empty_like(frames)
        for i in range(n):
            env = self.envs[i]
            if self._starts[i]:
                self._starts[i] = False
                env._begin_episode(None)
                action = None
            else:
                action = actions[i]
            out[i] = env._clean({"rgb": frames[i]}, action)["rgb"]
        self._actions = None
        result = dict(observations)
        result[self.rgb_key] = torch.from_numpy(out).to(rgb.device) if is_tensor else out
        return result
