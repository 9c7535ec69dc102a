"""gymnasium ObservationWrapper: raw vs decorrupted observations on a tiny recording env."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

from adapters.gym import FlowDecObservationWrapper, miniworld_action_map
from flowdec import AtomicAction, ConfigError, hookimpl
from flowdec.plugins import install, new_plugin_manager
from policies.mocks import RecordingDecorruptor

F = AtomicAction.FORWARD_25
L15, R15 = AtomicAction.TURN_LEFT_15, AtomicAction.TURN_RIGHT_15


class RecordingEnv(gymnasium.Env):
    """Frame k is filled with 10 k; records every raw observation it returns."""

    def __init__(self, as_dict: bool = False, length: int = 10):
        self.as_dict = as_dict
        self.length = length
        frame_space = gymnasium.spaces.Box(0, 255, (4, 5, 3), np.uint8)
        self.observation_space = (
            gymnasium.spaces.Dict({"rgb": frame_space}) if as_dict else frame_space
        )
        self.action_space = gymnasium.spaces.Discrete(8)
        self.raw: list = []

    def _obs(self):
        frame = np.full((4, 5, 3), 10 * self.t, np.uint8)
        obs = {"rgb": frame, "step": self.t} if self.as_dict else frame
        self.raw.append(obs)
        return obs

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        return self._obs(), 0.0, int(action) == 7, self.t >= self.length, {}


class Episodes:
    def __init__(self):
        self.events = []

    @hookimpl
    def flowdec_episode_start(self, episode_id):
        self.events.append("start")

    @hookimpl
    def flowdec_episode_end(self, episode_id):
        self.events.append("end")


def test_bare_frames_with_miniworld_actions():
    env = RecordingEnv()
    decorruptor = RecordingDecorruptor(delta=1)
    wrapped = FlowDecObservationWrapper(
        env, decorruptor, turn_unit=15, action_to_atomic=miniworld_action_map(15)
    )
    obs, _ = wrapped.reset(seed=0)
    seen = [obs]
    for action in [2, 2, 0, 1, 3, 7]:  # forward, forward, left, right, move_back, done
        obs, _, terminated, truncated, _ = wrapped.step(action)
        seen.append(obs)
    assert terminated
    assert decorruptor.actions == [None, F, F, L15, R15, None, AtomicAction.STOP]
    for clean, raw in zip(seen, env.raw, strict=True):
        np.testing.assert_array_equal(clean, raw + 1)
        assert np.all(raw == raw.flat[0])  # raw observation unchanged


def test_dict_observations_default_habitat_mapping_and_episode_hooks():
    pm = new_plugin_manager(load_entrypoints=False)
    decorruptor = RecordingDecorruptor(delta=2)
    install(decorruptor, plugin_manager=pm)
    episodes = Episodes()
    pm.register(episodes)
    env = RecordingEnv(as_dict=True, length=3)
    wrapped = FlowDecObservationWrapper(env, turn_unit=30, plugin_manager=pm)
    obs, _ = wrapped.reset()
    assert obs is not env.raw[0] and obs["step"] == 0 and np.all(obs["rgb"] == 2)
    for action in [1, 2, 3]:  # habitat ids
        obs, _, terminated, truncated, _ = wrapped.step(action)
    assert truncated
    assert decorruptor.actions == [None, F, AtomicAction.TURN_LEFT_30, AtomicAction.TURN_RIGHT_30]
    assert episodes.events == ["start", "end"]
    wrapped.reset()
    assert episodes.events == ["start", "end", "start"] and decorruptor.num_resets == 2


def test_callable_mapping_fail_open_and_strict():
    decorruptor = RecordingDecorruptor(fail_at={1})
    env = RecordingEnv()
    wrapped = FlowDecObservationWrapper(
        env, decorruptor, turn_unit=15, action_to_atomic=lambda a: AtomicAction.FORWARD_25
    )
    wrapped.reset()
    obs, *_ = wrapped.step(5)
    np.testing.assert_array_equal(obs, env.raw[-1])  # raw frame passed through
    assert wrapped.num_failures == 1 and isinstance(wrapped.last_error, RuntimeError)
    obs, *_ = wrapped.step(np.int64(5))
    assert np.all(obs == env.raw[-1] + 1) and decorruptor.actions == [None, F]
    strict = FlowDecObservationWrapper(
        RecordingEnv(), RecordingDecorruptor(fail_at={0}), turn_unit=15, strict=True
    )
    with pytest.raises(RuntimeError):
        strict.reset()
    with pytest.raises(ConfigError):
        FlowDecObservationWrapper(RecordingEnv(), turn_unit=15, action_to_atomic=3)


# --- gymnasium 1.x: make, check_env, seeded reset with the shipped FlowDec -------------------


class PatternEnv(gymnasium.Env):
    """64x64 frames that depend only on the step (not on the seed): any difference between two
    seeded resets of the wrapped env comes from the decorruptor."""

    metadata = {"render_modes": []}

    def __init__(self, length: int = 6):
        self.length = length
        self.observation_space = gymnasium.spaces.Box(0, 255, (64, 64, 3), np.uint8)
        self.action_space = gymnasium.spaces.Discrete(4)

    def _obs(self):
        yy, xx = np.mgrid[0:64, 0:64]
        frame = np.stack([xx * 4, yy * 4, (xx + yy + 16 * self.t) * 2], -1) % 256
        return frame.astype(np.uint8)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        return self._obs(), 0.0, int(action) == 0, self.t >= self.length, {}


ENV_ID = "FlowDecTest/Pattern-v0"


@pytest.fixture(scope="module")
def shipped_flowdec():
    import flowdec

    return flowdec.FlowDec.from_pretrained(steps=3)


@pytest.fixture
def made_env(shipped_flowdec):
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(ENV_ID, entry_point=PatternEnv)
    env = FlowDecObservationWrapper(gymnasium.make(ENV_ID), shipped_flowdec, turn_unit=15)
    yield env
    env.close()


def test_check_env_passes_on_a_made_env_with_the_shipped_flowdec(made_env):
    from gymnasium.utils.env_checker import check_env

    assert made_env.spec is not None
    assert made_env.spec.additional_wrappers[-1].kwargs["turn_unit"] == 15
    check_env(made_env, skip_render_check=True)
    rebuilt = made_env.spec.make()  # what check_env and gymnasium.make(spec) do
    assert isinstance(rebuilt, FlowDecObservationWrapper) and rebuilt.turn_unit == 15
    rebuilt.close()


def test_seeded_reset_reaches_flowdec(made_env):
    first, _ = made_env.reset(seed=123)
    again, _ = made_env.reset(seed=123)
    other, _ = made_env.reset(seed=7)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)  # only FlowDec's noise differs between the seeds
    step_a = made_env.step(1)[0]
    made_env.reset(seed=7)
    np.testing.assert_array_equal(made_env.step(1)[0], step_a)
    assert made_env.num_failures == 0


def test_make_vec_with_the_shipped_flowdec_is_seeded_and_matches_the_single_env(shipped_flowdec):
    """gymnasium.make_vec: the vector wrapper cleans both sub-envs in one call; a seeded reset
    reaches FlowDec; each row is what the single-env wrapper gives (within one uint8 level)."""
    from adapters.gym_vector import FlowDecVectorObservationWrapper

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(ENV_ID, entry_point=PatternEnv)
    envs = FlowDecVectorObservationWrapper(
        gymnasium.make_vec(ENV_ID, num_envs=2), shipped_flowdec, turn_unit=15
    )
    first, _ = envs.reset(seed=5)
    again, _ = envs.reset(seed=5)
    np.testing.assert_array_equal(first, again)
    stepped = envs.step(np.array([1, 2]))[0]
    assert envs.cleaner.batched and envs.cleaner.batch_calls == 3 and envs.num_failures == 0
    single = FlowDecObservationWrapper(gymnasium.make(ENV_ID), shipped_flowdec, turn_unit=15)
    alone, _ = single.reset(seed=5)
    for row in first:
        assert np.abs(row.astype(int) - alone).max() <= 1
    alone = single.step(1)[0]
    assert np.abs(stepped[0].astype(int) - alone).max() <= 1
    envs.close()
    single.close()
