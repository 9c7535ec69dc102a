"""NaVILA's hook: a habitat-baselines observation transformer, on habitat-lab v0.1.7 and 0.3.x.

habitat-baselines applies its ``ObservationTransformer`` list to every *batch* of observations (one
row per environment) after ``envs.step(actions)``: ``apply_obs_transforms_batch(batch_obs(obs),
transforms)``. :class:`FlowDecObservationTransformer` cleans the RGB rows and gives back a
batch of the type it was given (habitat's ``TensorDict`` stays a ``TensorDict``, so NaVILA's
``batch[0]["rgb"]`` works), with the same dtype and device. With a decorruptor that batches
(:class:`~flowdec.decorruptor.MultiStreamDecorruptor`: FlowDec, Dec-DPM) ONE decorruptor serves
every environment, one stream id per env, and each batch is ONE ``decorrupt_batch`` call; other
decorruptors get one instance (and one :class:`~flowdec.stream.FrameCleaner`) per environment,
row by row (:class:`~flowdec.stream.MultiStreamCleaner` does both).

Nothing here imports habitat when this module is imported. With habitat-baselines installed:

- :func:`register` makes a real ``ObservationTransformer`` subclass
  (:func:`habitat_transformer_class`), registers it as ``"FlowDecObservationTransformer"`` with
  ``baseline_registry``, adds a ``RL.POLICY.OBS_TRANSFORMS.FLOWDEC`` node to habitat-baselines'
  v0.1.7 default config and, on 0.3.x, stores the structured config ``flowdec_base`` (group
  ``habitat_baselines/rl/policy/obs_transforms``) so the schema accepts its keys. It also runs on
  import when habitat-baselines is already imported.
- ``python -m adapters.obs_transformer SCRIPT [ARGS ...]`` (or ``-m MODULE``) registers, then
  runs the agent's own launcher unchanged, e.g. NaVILA's::

      python -m adapters.obs_transformer run.py --run-type eval --exp-config \\
          vlnce_baselines/config/r2r_baselines/navila.yaml \\
          RL.POLICY.OBS_TRANSFORMS.ENABLED_TRANSFORMS "('FlowDecObservationTransformer',)"

Settings (:meth:`FlowDecObservationTransformer.from_config`): v0.1.7 reads the node
``RL.POLICY.OBS_TRANSFORMS.FLOWDEC`` of the trainer's config (upper-case keys), 0.3.x the
transformer's own structured node (lower-case keys), a mapping works too:

- ``decorruptor``: a registered name or ``pkg.mod:Class`` (default ``"flowdec"``);
- ``decorruptor_kwargs``: its keyword arguments; ``device``: passed to it when set;
- ``turn_unit``: v0.1.7 defaults to the task config's ``SIMULATOR.TURN_ANGLE`` (and must equal
  it); required on 0.3.x;
- ``rgb_key`` (``"rgb"``), ``strict`` (False), ``channel_order`` (``"rgb"``),
  ``follow_vector_envs`` (True), ``batch_streams`` (True: one batched call when the decorruptor
  can; False: one decorruptor per env, row by row).

An unknown key is a :class:`~flowdec.errors.ConfigError`.

Actions. A transformer sees no actions; the trainer's vector env does. With
``follow_vector_envs`` (the default for a transformer built from a config), habitat's
``VectorEnv`` reports to it: ``async_step_at(i, action)`` (which ``step``, ``step_at`` and
``async_step`` go through) gives env ``i``'s atomic action, ``wait_step_at`` its done flag,
``reset`` / ``reset_at(i)`` start episodes, ``pause_at(i)`` / ``resume_all`` drop and restore env
``i``'s state as the rows shift. No trainer code changes. Elsewhere: :meth:`attach` wraps one
vector env, or call :meth:`record_step` after ``envs.step``.

Rules: the first batch starts an episode in every environment; a done env's next row is a new
episode's first frame (action None); a row whose env did not report a step since the previous
batch, or whose action is not a habitat action, gets ``action=None`` mid-episode. Fail-open per
row (:mod:`flowdec.stream`): a row whose cleaning fails is the caller's own; ``strict=True``
raises. When a batched call fails, the rows are retried one by one, so one bad row does not
cost the others; failures are counted per env (``envs[i].num_failures``).
"""

from __future__ import annotations

import copy
import dataclasses
import os
import runpy
import sys
import weakref
from collections.abc import Callable, Hashable, Mapping, Sequence
from typing import Any

import numpy as np
import torch

from adapters._common import atomic_from_habitat
from flowdec.actions import AtomicAction, check_turn_unit
from flowdec.decorruptor import DECORRUPTORS, Decorruptor
from flowdec.errors import ConfigError, FrameError, RegistryError
from flowdec.stream import ChannelOrder, FrameCleaner, MultiStreamCleaner, StreamCounts

#: The name the transformer is registered under (``ENABLED_TRANSFORMS`` / ``type``).
TRANSFORMER_NAME = "FlowDecObservationTransformer"
#: v0.1.7: the node under ``RL.POLICY.OBS_TRANSFORMS``; 0.3.x: the structured config's name.
V017_NODE = "FLOWDEC"
STRUCTURED_CONFIG_NAME = "flowdec_base"
STRUCTURED_CONFIG_GROUP = "habitat_baselines/rl/policy/obs_transforms"

#: setting -> default (None: see the module docstring)
SETTINGS: dict[str, Any] = {
    "decorruptor": "flowdec",
    "decorruptor_kwargs": None,
    "turn_unit": None,
    "rgb_key": "rgb",
    "strict": False,
    "channel_order": "rgb",
    "device": None,
    "follow_vector_envs": True,
    "batch_streams": True,
}
_MISSING_MARK = "???"  # omegaconf's MISSING


class FlowDecObservationTransformer(torch.nn.Module):
    """Cleans ``batch[rgb_key]`` (N x H x W x 3 uint8, a torch tensor or a numpy array).

    Args:
        decorruptor: a zero-argument factory returning a new :class:`~flowdec.Decorruptor`
            (called once if its product batches, else once per environment), one
            :class:`~flowdec.decorruptor.MultiStreamDecorruptor` (shared by every env), or one
            plain Decorruptor (batches of one env only).
        turn_unit: the benchmark's turn unit in degrees.
        rgb_key: the batch key of the RGB frames.
        strict: raise instead of passing a row through when cleaning fails.
        channel_order: "rgb" (habitat) or "bgr".
        batch: one batched call per batch when the decorruptor can (False: one per env).

    Attributes:
        envs: per environment (row), what was done on its stream: its
            :class:`~flowdec.stream.FrameCleaner`, or a :class:`~flowdec.stream.StreamCounts`
            with a shared batching decorruptor (``decorruptor``, ``num_frames``,
            ``num_failures``, ``last_error`` either way);
        cleaner: the :class:`~flowdec.stream.MultiStreamCleaner` (``batched``,
            ``batch_calls``, ``row_fallbacks``), made at the first batch;
        ``num_failures`` / ``last_error``: over all envs.
    """

    def __init__(
        self,
        decorruptor: Callable[[], Decorruptor] | Decorruptor,
        *,
        turn_unit: int,
        rgb_key: str = "rgb",
        strict: bool = False,
        channel_order: ChannelOrder = "rgb",
        batch: bool = True,
    ):
        super().__init__()
        if not isinstance(decorruptor, Decorruptor) and not callable(decorruptor):
            raise TypeError(f"expected a Decorruptor or a factory, got {decorruptor!r}")
        self._source = decorruptor
        self.turn_unit = check_turn_unit(turn_unit)
        self.rgb_key = rgb_key
        self.strict = bool(strict)
        self.channel_order: ChannelOrder = channel_order
        self.batch = bool(batch)
        FrameCleaner(strict=strict, rgb_key=rgb_key, channel_order=channel_order)  # checks
        self.cleaner: MultiStreamCleaner | None = None
        self._rows: list[Hashable] = []  # the stream id of each row's env
        self._next_stream = 0
        self._starts: list[bool] = []
        self._actions: dict[int, AtomicAction | None] = {}
        self._paused: list[tuple[int, Hashable, bool]] = []

    # --- building ------------------------------------------------------------------------

    @classmethod
    def from_config(cls, config: Any) -> FlowDecObservationTransformer:
        """Build from habitat-baselines' config (see the module docstring for both layouts).

        Args:
            config: v0.1.7's whole trainer config (``config.RL.POLICY.OBS_TRANSFORMS.FLOWDEC``,
                ``config.TASK_CONFIG.SIMULATOR.TURN_ANGLE``), 0.3.x's transformer node (with
                ``type``), or a mapping / object with the lower-case settings.

        Raises:
            ConfigError: an unknown setting, a bad value, or no turn unit.
            RegistryError: an unknown decorruptor name.
        """
        settings = read_settings(config)
        factory = DECORRUPTORS.resolve(settings["decorruptor"])
        kwargs = dict(settings["decorruptor_kwargs"] or {})
        if settings["device"]:
            kwargs.setdefault("device", settings["device"])
        transformer = cls(
            lambda: factory(**kwargs),
            turn_unit=settings["turn_unit"],
            rgb_key=settings["rgb_key"],
            strict=settings["strict"],
            channel_order=settings["channel_order"],
            batch=settings["batch_streams"],
        )
        if settings["follow_vector_envs"]:
            transformer.follow_vector_envs()
        return transformer

    def transform_observation_space(self, observation_space: Any, **kwargs: Any) -> Any:
        """The space is unchanged: same keys, shapes and dtypes."""
        return observation_space

    @property
    def envs(self) -> list[FrameCleaner | StreamCounts]:
        """Per row (environment not paused), what was done on its stream."""
        if self.cleaner is None:
            return []
        return [self.cleaner.stream(s) for s in self._rows]

    @property
    def num_failures(self) -> int:
        return 0 if self.cleaner is None else self.cleaner.num_failures

    @property
    def last_error(self) -> BaseException | None:
        return None if self.cleaner is None else self.cleaner.last_error

    def _grow(self, n: int) -> None:
        if self.cleaner is None:
            self.cleaner = MultiStreamCleaner(
                self._source, batch=self.batch, strict=self.strict, channel_order=self.channel_order
            )
        if n > 1 and not self.cleaner.batched and isinstance(self._source, Decorruptor):
            raise ConfigError(
                f"a batch of {n} environments needs a decorruptor factory or a "
                f"MultiStreamDecorruptor, not one {type(self._source).__name__} instance"
            )
        while len(self._rows) < n:
            self._rows.append(self._next_stream)
            self._next_stream += 1
            if len(self._starts) < len(self._rows):
                self._starts.append(True)

    # --- what the vector env did ---------------------------------------------------------

    def record_step(self, actions: Sequence[Any] | Any, dones: Sequence[bool] | Any = None) -> None:
        """What ``envs.step(actions)`` did, for a loop that calls it by hand.

        Args:
            actions: per environment, a habitat action (id, name, ``{"action": ...}``), an
                :class:`AtomicAction`, or a (N,) / (N, 1) tensor or array of ids.
            dones: per environment, True if its episode ended (its next frame starts a new one);
                habitat-baselines' ``not_done_masks`` inverted.
        """
        if isinstance(actions, (torch.Tensor, np.ndarray)):
            actions = list(np.asarray(torch.as_tensor(actions).cpu()).reshape(-1))
        actions = list(actions)
        flags = None
        if dones is not None:
            flags = [bool(d) for d in np.asarray(torch.as_tensor(dones).cpu()).reshape(-1)]
            if len(flags) != len(actions):
                raise ConfigError(f"{len(actions)} actions but {len(flags)} done flags")
        for i, action in enumerate(actions):
            self.record_env_step(i, action)
            if flags is not None:
                self.record_env_done(i, flags[i])

    def record_env_step(self, index: int, action: Any) -> None:
        """Env ``index`` executed ``action`` (a habitat action or an AtomicAction)."""
        self._actions[int(index)] = atomic_from_habitat(action, self.turn_unit)

    def record_env_done(self, index: int, done: bool) -> None:
        """Env ``index``'s episode ended: its next row is a new episode's first frame."""
        if done:
            self._mark_start(int(index))

    def record_reset(self, index: int | None = None) -> None:
        """Env ``index`` (None: every env) was reset: its next row starts an episode."""
        if index is None:
            self._starts = [True] * len(self._starts)
        else:
            self._mark_start(int(index))

    def _mark_start(self, index: int) -> None:
        self._grow_flags(index + 1)
        self._starts[index] = True

    def _grow_flags(self, n: int) -> None:
        # flags for envs whose cleaner is made at their first row (True: they start anyway)
        while len(self._starts) < n:
            self._starts.append(True)

    def record_pause(self, index: int) -> None:
        """Env ``index`` was paused: later envs (and rows) shift down by one."""
        index = int(index)
        if index < len(self._rows):
            self._paused.append((index, self._rows.pop(index), self._starts.pop(index)))
        elif index < len(self._starts):
            self._starts.pop(index)
        self._actions = {
            (i if i < index else i - 1): a for i, a in self._actions.items() if i != index
        }

    def record_resume_all(self) -> None:
        """The paused envs are back at their indices (as ``VectorEnv.resume_all`` does)."""
        for index, stream, start in reversed(self._paused):
            self._rows.insert(index, stream)
            self._starts.insert(index, start)
        self._paused = []

    def attach(self, envs: Any) -> Any:
        """Wrap one vector env instance so it reports its steps, dones and resets here.

        Wraps ``async_step_at``, ``wait_step_at``, ``reset``, ``reset_at``, ``pause_at`` and
        ``resume_all`` where the object has them (``step``, ``step_at``, ``async_step`` and
        ``wait_step`` go through these in habitat's ``VectorEnv``). Returns ``envs``.
        """
        followers = envs.__dict__.setdefault("_flowdec_followers", [])
        if not followers:
            for name, hook in _HOOKS.items():
                original = getattr(envs, name, None)
                if callable(original):
                    setattr(envs, name, _instance_hook(original, hook, envs))
        if self not in followers:
            followers.append(self)
        return envs

    def follow_vector_envs(self) -> bool:
        """Have every habitat ``VectorEnv`` of this process report here (see the module
        docstring). False when habitat is not importable (nothing to follow)."""
        try:
            from habitat.core.vector_env import VectorEnv
        except ImportError:
            return False
        patch_vector_env_class(VectorEnv)
        _FOLLOWERS.add(self)
        return True

    # --- the batch -----------------------------------------------------------------------

    def forward(self, observations: Mapping[str, Any]) -> Mapping[str, Any]:
        """A new batch of the input's type with ``rgb_key`` cleaned (one batched call, or row
        by row; see the class docstring)."""
        if self.rgb_key not in observations:
            keys = sorted(map(str, observations))
            raise FrameError(f"batch has no {self.rgb_key!r} key; keys: {keys}")
        rgb = observations[self.rgb_key]
        is_tensor = isinstance(rgb, torch.Tensor)
        frames = rgb.detach().cpu().numpy() if is_tensor else np.asarray(rgb)
        if frames.ndim != 4:
            raise FrameError(f"batch[{self.rgb_key!r}] must be N x H x W x C, got {frames.shape}")
        n = frames.shape[0]
        self._grow(n)
        self._grow_flags(n)
        starts = [i for i in range(n) if self._starts[i]]
        for i in starts:
            self._starts[i] = False
        self.cleaner.start_episode([self._rows[i] for i in starts])
        actions = [None if i in starts else self._actions.get(i) for i in range(n)]
        out = self.cleaner.clean_frames(frames, actions, self._rows[:n])
        self._actions = {}
        value = torch.from_numpy(out).to(rgb.device) if is_tensor else out
        return _with_item(observations, self.rgb_key, value)


def _with_item(batch: Mapping[str, Any], key: str, value: Any) -> Mapping[str, Any]:
    """A shallow copy of ``batch`` of the same type (TensorDict stays TensorDict), ``key`` set."""
    try:
        result = copy.copy(batch)
        if result is batch:
            raise TypeError("copy returned the same object")
        result[key] = value  # type: ignore[index]
        return result
    except Exception:  # noqa: BLE001 -- a read-only or exotic mapping: a plain dict then
        return {**batch, key: value}


# --- settings ------------------------------------------------------------------------------


def _has(obj: Any, key: str) -> bool:
    if isinstance(obj, Mapping):
        return key in obj
    return hasattr(obj, key)


def _get(obj: Any, key: str, default: Any = None) -> Any:
    if isinstance(obj, Mapping):
        return obj.get(key, default)
    return getattr(obj, key, default)


def _keys(obj: Any) -> list[str]:
    if obj is None:
        return []
    if isinstance(obj, Mapping):
        return [str(k) for k in obj.keys()]
    if dataclasses.is_dataclass(obj):
        return [f.name for f in dataclasses.fields(obj)]
    return [k for k in vars(obj) if not k.startswith("_")]


def read_settings(config: Any) -> dict[str, Any]:
    """The transformer's settings (lower-case keys, defaults filled) from either layout."""
    task_turn = None
    if _has(config, "RL"):  # v0.1.7: the whole trainer config
        transforms = _get(_get(_get(config, "RL"), "POLICY"), "OBS_TRANSFORMS")
        node = _get(transforms, V017_NODE) if transforms is not None else None
        raw = {k.lower(): _get(node, k) for k in _keys(node)}
        task_turn = _get(_get(_get(config, "TASK_CONFIG"), "SIMULATOR"), "TURN_ANGLE")
    else:  # 0.3.x transformer node, or a plain mapping / object
        raw = {k: _get(config, k) for k in _keys(config) if k != "type"}
    unknown = sorted(set(raw) - set(SETTINGS))
    if unknown:
        raise ConfigError(
            f"unknown {TRANSFORMER_NAME} setting(s) {unknown}; known: {sorted(SETTINGS)}"
        )
    settings = {k: (raw[k] if raw.get(k) is not None else v) for k, v in SETTINGS.items()}
    if settings["turn_unit"] in (-1, _MISSING_MARK, ""):
        settings["turn_unit"] = None
    if task_turn is not None:
        if settings["turn_unit"] is None:
            settings["turn_unit"] = int(task_turn)
        elif int(settings["turn_unit"]) != int(task_turn):
            raise ConfigError(
                f"{V017_NODE}.TURN_UNIT {settings['turn_unit']} differs from the simulator's "
                f"TURN_ANGLE {task_turn}"
            )
    if settings["turn_unit"] is None:
        raise ConfigError(
            f"{TRANSFORMER_NAME}: turn_unit is required (15 for R2R-CE, 30 for RxR-CE)"
        )
    settings["turn_unit"] = check_turn_unit(int(settings["turn_unit"]))
    if not isinstance(settings["decorruptor"], str) or not settings["decorruptor"]:
        raise ConfigError(
            f"decorruptor must be a registered name or pkg.module:Class, got "
            f"{settings['decorruptor']!r}"
        )
    kwargs = settings["decorruptor_kwargs"]
    if kwargs is not None and not isinstance(kwargs, Mapping):
        raise ConfigError(f"decorruptor_kwargs must be a mapping, got {kwargs!r}")
    settings["decorruptor_kwargs"] = {str(k): v for k, v in (kwargs or {}).items()}
    settings["strict"] = bool(settings["strict"])
    settings["follow_vector_envs"] = bool(settings["follow_vector_envs"])
    settings["batch_streams"] = bool(settings["batch_streams"])
    return settings


# --- habitat-baselines ---------------------------------------------------------------------

_SUBCLASSES: dict[type, type] = {}


def habitat_transformer_class() -> type:
    """:class:`FlowDecObservationTransformer` as a subclass of habitat-baselines'
    ``ObservationTransformer`` (imports habitat-baselines; ImportError without it)."""
    from habitat_baselines.common.obs_transformers import ObservationTransformer

    if ObservationTransformer not in _SUBCLASSES:
        _SUBCLASSES[ObservationTransformer] = type(
            TRANSFORMER_NAME,
            (FlowDecObservationTransformer, ObservationTransformer),
            {"__module__": __name__, "__doc__": FlowDecObservationTransformer.__doc__},
        )
    return _SUBCLASSES[ObservationTransformer]


def register() -> type:
    """Register the transformer with habitat-baselines (idempotent) and its config defaults.

    Returns:
        The registered ``ObservationTransformer`` subclass.

    Raises:
        ImportError: habitat-baselines is not installed.
        RegistryError: another class is registered under ``"FlowDecObservationTransformer"``.
    """
    from habitat_baselines.common.baseline_registry import baseline_registry

    cls = habitat_transformer_class()
    existing = baseline_registry.get_obs_transformer(TRANSFORMER_NAME)
    if existing is None:
        baseline_registry.register_obs_transformer(cls, name=TRANSFORMER_NAME)
    elif existing is not cls:
        raise RegistryError(f"{existing!r} is already registered as {TRANSFORMER_NAME!r}")
    _add_v017_defaults()
    _store_structured_config()
    return cls


def _add_v017_defaults() -> None:
    """v0.1.7: put ``RL.POLICY.OBS_TRANSFORMS.FLOWDEC`` into habitat-baselines' default config,
    so the agent's yaml files and command-line options can set it."""
    try:
        from habitat_baselines.config import default
    except ImportError:
        return
    base = getattr(default, "_C", None)
    transforms = _get(_get(_get(base, "RL"), "POLICY"), "OBS_TRANSFORMS")
    if transforms is None or _has(transforms, V017_NODE):
        return
    node = type(transforms)()
    values = {**SETTINGS, "turn_unit": -1, "device": "", "decorruptor_kwargs": type(transforms)()}
    for key, value in values.items():
        setattr(node, key.upper(), value)
    setattr(transforms, V017_NODE, node)


def _store_structured_config() -> type | None:
    """0.3.x: a structured ``ObsTransformConfig`` for our keys in Hydra's ConfigStore."""
    try:
        from habitat_baselines.config.default_structured_configs import ObsTransformConfig
        from hydra.core.config_store import ConfigStore
    except ImportError:
        return None
    try:
        from omegaconf import MISSING
    except ImportError:
        MISSING = _MISSING_MARK  # noqa: N806
    fields = [
        ("type", str, dataclasses.field(default=TRANSFORMER_NAME)),
        ("decorruptor", str, dataclasses.field(default=SETTINGS["decorruptor"])),
        ("decorruptor_kwargs", dict[str, Any], dataclasses.field(default_factory=dict)),
        ("turn_unit", int, dataclasses.field(default=MISSING)),
        ("rgb_key", str, dataclasses.field(default="rgb")),
        ("strict", bool, dataclasses.field(default=False)),
        ("channel_order", str, dataclasses.field(default="rgb")),
        ("device", str, dataclasses.field(default="")),
        ("follow_vector_envs", bool, dataclasses.field(default=True)),
        ("batch_streams", bool, dataclasses.field(default=True)),
    ]
    node = dataclasses.make_dataclass(
        "FlowDecObsTransformConfig", fields, bases=(ObsTransformConfig,)
    )
    store = ConfigStore.instance()
    store.store(group=STRUCTURED_CONFIG_GROUP, name=STRUCTURED_CONFIG_NAME, node=node)
    return node


# --- following habitat's VectorEnv --------------------------------------------------------

_FOLLOWERS: weakref.WeakSet[FlowDecObservationTransformer] = weakref.WeakSet()


def _done_of(result: Any) -> bool | None:
    """The done flag of one env's step result: (obs, reward, done, info) or gymnasium's 5."""
    if isinstance(result, (tuple, list)):
        if len(result) == 4:
            return bool(result[2])
        if len(result) == 5:
            return bool(result[2]) or bool(result[3])
    return None


def _on_async_step_at(t: FlowDecObservationTransformer, args: tuple, result: Any) -> None:
    t.record_env_step(args[0], args[1])


def _on_wait_step_at(t: FlowDecObservationTransformer, args: tuple, result: Any) -> None:
    done = _done_of(result)
    if done:
        t.record_env_done(args[0], True)


def _on_reset(t: FlowDecObservationTransformer, args: tuple, result: Any) -> None:
    t.record_reset(None)


def _on_reset_at(t: FlowDecObservationTransformer, args: tuple, result: Any) -> None:
    t.record_reset(args[0])


def _on_pause_at(t: FlowDecObservationTransformer, args: tuple, result: Any) -> None:
    t.record_pause(args[0])


def _on_resume_all(t: FlowDecObservationTransformer, args: tuple, result: Any) -> None:
    t.record_resume_all()


#: VectorEnv method -> what it tells a transformer (called after the method, with its args)
_HOOKS: dict[str, Callable[[FlowDecObservationTransformer, tuple, Any], None]] = {
    "async_step_at": _on_async_step_at,
    "wait_step_at": _on_wait_step_at,
    "reset": _on_reset,
    "reset_at": _on_reset_at,
    "pause_at": _on_pause_at,
    "resume_all": _on_resume_all,
}


def _positional(name: str, args: tuple, kwargs: dict) -> tuple:
    """The arguments the hooks read, whether passed by position or by keyword."""
    if name in ("async_step_at",):
        index = args[0] if args else kwargs.get("index_env")
        action = args[1] if len(args) > 1 else kwargs.get("action")
        return (index, action)
    if name in ("wait_step_at", "reset_at", "pause_at"):
        return (args[0] if args else next(iter(kwargs.values())),)
    return ()


def _instance_hook(original: Callable, hook: Callable, envs: Any) -> Callable:
    name = original.__name__

    def wrapped(*args: Any, **kwargs: Any) -> Any:
        result = original(*args, **kwargs)
        for t in list(envs.__dict__.get("_flowdec_followers", [])):
            hook(t, _positional(name, args, kwargs), result)
        return result

    wrapped.__name__ = name
    wrapped.__doc__ = original.__doc__
    return wrapped


def patch_vector_env_class(cls: type) -> None:
    """Make every instance of ``cls`` (habitat's ``VectorEnv``) report to the transformers that
    follow vector envs (idempotent)."""
    if cls.__dict__.get("_flowdec_patched", False):
        return
    for name, hook in _HOOKS.items():
        original = getattr(cls, name, None)
        if not callable(original):
            continue

        def make(original: Callable = original, hook: Callable = hook, name: str = name):
            def method(self: Any, *args: Any, **kwargs: Any) -> Any:
                result = original(self, *args, **kwargs)
                for t in list(_FOLLOWERS):
                    hook(t, _positional(name, args, kwargs), result)
                return result

            method.__name__ = name
            method.__doc__ = original.__doc__
            return method

        setattr(cls, name, make())
    cls._flowdec_patched = True  # type: ignore[attr-defined]


# --- the launcher --------------------------------------------------------------------------

USAGE = "usage: python -m adapters.obs_transformer SCRIPT [ARGS ...] | -m MODULE [ARGS ...]"


def main(argv: list[str] | None = None) -> int:
    """Register with habitat-baselines, then run the agent's own launcher as ``__main__``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if argv else 2
    try:
        register()
    except ImportError as err:
        print(f"adapters.obs_transformer: error: needs habitat-baselines: {err}", file=sys.stderr)
        return 2
    if argv[0] == "-m":
        if len(argv) < 2:
            print(USAGE, file=sys.stderr)
            return 2
        sys.argv = argv[1:]
        runpy.run_module(argv[1], run_name="__main__", alter_sys=True)
        return 0
    sys.argv = argv
    sys.path.insert(0, os.path.dirname(os.path.abspath(argv[0])))
    runpy.run_path(argv[0], run_name="__main__")
    return 0


if "habitat_baselines" in sys.modules:  # the agent's process has it already: register now
    try:
        register()
    except (ImportError, RegistryError):  # a partial install, or someone else's class
        pass


if __name__ == "__main__":
    raise SystemExit(main())
