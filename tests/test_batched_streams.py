"""Several streams at once (issue 21, item 3): the MultiStreamDecorruptor interface, the
MultiStreamCleaner, the observation transformer's one call per batch and the gymnasium vector-env
wrapper, each row independent of its batch."""

from __future__ import annotations

from collections.abc import Hashable

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from habitat_standins import FrameEnv, VectorEnv, batch_obs

from adapters.gym_vector import FlowDecVectorObservationWrapper
from adapters.obs_transformer import FlowDecObservationTransformer
from flowdec import (
    ActionError,
    AtomicAction,
    ConfigError,
    DecorruptorError,
    FrameError,
    MultiStreamDecorruptor,
)
from flowdec.baselines.dpm import DecDPM, DPMConfig, DPMModel
from flowdec.centroids import ActionCentroids
from flowdec.codec import CodecConfig, LatentCodec
from flowdec.filter import FlowDec, FlowDecConfig
from flowdec.stream import MultiStreamCleaner, StreamCounts
from flowdec.velocity import VelocityNet, VelocityNetConfig
from policies.mocks import RecordingDecorruptor

F = AtomicAction.FORWARD_25
L15, R15 = AtomicAction.TURN_LEFT_15, AtomicAction.TURN_RIGHT_15
C = 4


# --- helpers -------------------------------------------------------------------------------


class BatchSpy(MultiStreamDecorruptor):
    """Adds ``delta`` to every pixel; logs each call's stream ids and actions, and every
    ``reset_streams`` / ``end_stream``. A batch holding a stream of ``bad`` raises; with
    ``refuse_batches`` any batch of more than one row raises."""

    name = "batch-spy"

    def __init__(self, delta: int = 1, bad: set | None = None, refuse_batches: bool = False):
        self.delta = delta
        self.bad = set(bad or ())
        self.refuse_batches = refuse_batches
        self.calls: list[tuple[list, list]] = []
        self.resets: list[list] = []
        self.ended: list = []
        self.full_resets = 0

    def reset(self, seed: int | None = None) -> None:
        self.full_resets += 1

    def reset_streams(self, stream_ids) -> None:
        self.resets.append(list(stream_ids))

    def end_stream(self, stream_id: Hashable) -> bool:
        self.ended.append(stream_id)
        return True

    def _decorrupt_batch(self, frames, actions, stream_ids):
        self.calls.append((list(stream_ids), list(actions)))
        if self.refuse_batches and len(stream_ids) > 1:
            raise RuntimeError("BatchSpy: scripted batch failure")
        if self.bad & set(stream_ids):
            raise RuntimeError(f"BatchSpy: scripted failure on {sorted(self.bad)}")
        return (frames.astype(np.uint16) + self.delta).astype(np.uint8)

    def actions_of(self, stream) -> list:
        """The action each successful-or-not call gave ``stream``, in order."""
        return [a[ids.index(stream)] for ids, a in self.calls if stream in ids]


def tiny_codec() -> LatentCodec:
    cfg = CodecConfig(
        frame_size=16, block_out_channels=(8, 16), latent_channels=C, norm_num_groups=8,
        scaling_factor=4.0,
    )  # fmt: skip
    return LatentCodec.from_config(cfg, seed=0)


def tiny_flowdec() -> FlowDec:
    """A tiny random FlowDec whose every later frame runs c3 (w_theta 0): temporal state matters."""
    net = VelocityNet(
        VelocityNetConfig(
            latent_channels=C, block_out_channels=(8, 16), norm_num_groups=8, attention=False
        ),
        seed=0,
    )
    centroids = ActionCentroids()
    rng = np.random.default_rng(0)
    for a in (F, L15, R15):
        centroids.update(a, rng.normal(size=(4, C, 8, 8)))
    return FlowDec(tiny_codec(), net, centroids, FlowDecConfig(steps=2, w_theta=0.0))


def scenes(n: int, seed: int = 0, side: int = 16) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, side, side, 3), dtype=np.uint8)


def levels_apart(a: np.ndarray, b: np.ndarray) -> int:
    return int(np.abs(a.astype(np.int16) - b.astype(np.int16)).max())


# --- the interface -------------------------------------------------------------------------


def test_a_row_is_its_single_stream_output_whatever_the_batch_and_position():
    """Three streams, three frames each (c3 on every later frame): alone, all together, and in
    batches of other sizes and orders give the same frames within one uint8 level."""
    frames = {s: scenes(3, seed=k) for k, s in enumerate("abc")}
    actions = {"a": [None, F, L15], "b": [None, R15, F], "c": [None, F, F]}
    alone = {}
    for s in "abc":
        fd = tiny_flowdec()
        alone[s] = [fd.decorrupt(frames[s][t], actions[s][t]) for t in range(3)]
        assert fd.last_stats.c3_ran
    together = tiny_flowdec()
    mixed = tiny_flowdec()
    layouts = [["a", "b", "c"], ["c", "a"], ["b", "c", "a"]]  # "b" alone at step 1 below
    for t in range(3):
        out = together.decorrupt_batch(
            np.stack([frames[s][t] for s in "abc"]), [actions[s][t] for s in "abc"], list("abc")
        )
        for i, s in enumerate("abc"):
            assert levels_apart(out[i], alone[s][t]) <= 1, (s, t)
        order = layouts[t]
        out = mixed.decorrupt_batch(
            [frames[s][t] for s in order], [actions[s][t] for s in order], order
        )
        for i, s in enumerate(order):
            assert levels_apart(out[i], alone[s][t]) <= 1, (s, t, order)
        if t == 1:  # "b"'s step 1 in a batch of its own
            out = mixed.decorrupt_batch(frames["b"][1][None], [R15], ["b"])
            assert levels_apart(out[0], alone["b"][1]) <= 1
    assert mixed.state("b").index == 2 and mixed.state("a").index == 2


def test_bad_batches_raise_typed_errors_and_the_input_stays_read_only():
    spy = BatchSpy()
    f = scenes(2)
    before = f.copy()
    out = spy.decorrupt_batch(f)  # defaults: first frames on streams 0, 1
    assert spy.calls == [([0, 1], [None, None])] and np.array_equal(f, before)
    assert out.flags.writeable and not np.may_share_memory(out, f)
    with pytest.raises(ConfigError, match="one action and one stream id"):
        spy.decorrupt_batch(f, [None])
    with pytest.raises(ConfigError, match="one action and one stream id"):
        spy.decorrupt_batch(f, [None, None], ["a"])
    with pytest.raises(ConfigError, match="distinct"):
        spy.decorrupt_batch(f, None, ["a", "a"])
    with pytest.raises(ConfigError, match="hashable"):
        spy.decorrupt_batch(f, None, [["a"], "b"])
    with pytest.raises(FrameError, match="one size"):
        spy.decorrupt_batch([f[0], np.zeros((8, 8, 3), np.uint8)])
    with pytest.raises(FrameError, match="empty"):
        spy.decorrupt_batch(np.zeros((0, 4, 4, 3), np.uint8))
    with pytest.raises(FrameError, match="uint8"):
        spy.decorrupt_batch(f.astype(np.float32))
    with pytest.raises(FrameError):
        spy.decorrupt_batch(f[0])  # one frame is not a batch
    with pytest.raises(ActionError):
        spy.decorrupt_batch(f, ["forward", None])
    assert len(spy.calls) == 1  # none of the bad batches reached the subclass

    class Writer(BatchSpy):
        def _decorrupt_batch(self, frames, actions, stream_ids):
            frames[0, 0, 0] = 0
            return frames

    class Echo(BatchSpy):
        def _decorrupt_batch(self, frames, actions, stream_ids):
            return frames

    class Wrong(BatchSpy):
        def _decorrupt_batch(self, frames, actions, stream_ids):
            return frames[:1]

    with pytest.raises(DecorruptorError, match="read-only"):
        Writer().decorrupt_batch(f)
    echo = Echo().decorrupt_batch(f)
    assert np.array_equal(echo, f) and not np.may_share_memory(echo, f) and echo.flags.writeable
    with pytest.raises(FrameError, match="expected"):
        Wrong().decorrupt_batch(f)
    single = Echo().decorrupt(f[0])  # decorrupt = a batch of one on SINGLE_STREAM
    assert np.array_equal(single, f[0]) and np.array_equal(f, before)


def test_flowdec_and_dec_dpm_batch_through_the_interface():
    fd = tiny_flowdec()
    assert isinstance(fd, MultiStreamDecorruptor)
    f = scenes(3, seed=5)
    fd.decorrupt_batch(f, None, ["x", "y", "z"])
    fd.reset_streams(["y"])
    assert fd.state("y") is None and fd.state("x").index == 0
    assert fd.end_stream("z") and fd.num_streams == 1
    with pytest.raises(ConfigError, match="distinct"):
        fd.decorrupt_batch(f[:2], None, ["x", "x"])
    dpm = DecDPM(
        DPMModel(
            DPMConfig(
                unet=VelocityNetConfig(
                    latent_channels=C, block_out_channels=(8, 16), attention=False,
                    norm_num_groups=8,
                ),
                num_train_timesteps=20,
                num_inference_steps=2,
            ),
            seed=0,
        ),
        tiny_codec(),
    )  # fmt: skip
    assert isinstance(dpm, MultiStreamDecorruptor)
    batch = dpm.decorrupt_batch(f, [None, F, L15], ["p", "q", "r"])
    for i in range(3):
        assert levels_apart(batch[i], dpm.decorrupt(f[i])) <= 1
    assert not dpm.end_stream("p")  # stateless
    with pytest.raises(ConfigError):
        dpm.decorrupt_batch(f, [None])


# --- the multi-stream cleaner --------------------------------------------------------------


def test_cleaner_keeps_good_rows_when_one_row_is_bad_and_resets_only_that_stream():
    spy = BatchSpy(bad={"b"})
    cleaner = MultiStreamCleaner(spy)
    f = scenes(3, seed=2)
    out = cleaner.clean_frames(f, [None, None, None], ["a", "b", "c"])
    assert np.array_equal(out[[0, 2]], f[[0, 2]] + 1) and np.array_equal(out[1], f[1])
    assert [ids for ids, _ in spy.calls] == [["a", "b", "c"], ["a"], ["b"], ["c"]]
    assert spy.resets == [["b"]]  # its temporal link is broken; the others keep theirs
    assert [cleaner.stream(s).num_failures for s in "abc"] == [0, 1, 0]
    assert cleaner.num_failures == 1 and cleaner.row_fallbacks == 1 and cleaner.batch_calls == 1
    assert isinstance(cleaner.last_error, DecorruptorError)
    assert isinstance(cleaner.stream("a"), StreamCounts) and cleaner.num_frames == 3
    with pytest.raises(ConfigError, match="distinct"):
        cleaner.clean_frames(f[:2], [None, None], ["a", "a"])
    with pytest.raises(ConfigError, match="hashable"):
        cleaner.clean_frames(f[:2], [None, None], [["a"], "b"])
    with pytest.raises(FrameError):
        cleaner.clean_frames(f[0], [None], ["a"])
    strict = MultiStreamCleaner(BatchSpy(bad={"b"}), strict=True)
    with pytest.raises(DecorruptorError):
        strict.clean_frames(f, [None] * 3, ["a", "b", "c"])


def test_cleaner_rgba_bgr_and_a_plain_decorruptor_per_stream():
    rgba = np.concatenate([scenes(2, seed=4), np.full((2, 16, 16, 1), 7, np.uint8)], axis=-1)
    before = rgba.copy()
    spy = BatchSpy()
    out = MultiStreamCleaner(spy, channel_order="bgr").clean_frames(rgba, [None, None], [0, 1])
    assert np.array_equal(rgba, before) and out.shape == rgba.shape
    assert np.array_equal(out[..., 3], rgba[..., 3])  # the caller's alpha
    np.testing.assert_array_equal(out[..., :3], before[..., :3] + 1)  # +1 commutes with BGR
    made = []

    def factory():
        made.append(RecordingDecorruptor(delta=2))
        return made[-1]

    per_stream = MultiStreamCleaner(factory)
    assert not per_stream.batched
    f = scenes(2, seed=1)
    per_stream.clean_frames(f, [None, None], ["a", "b"])
    out = per_stream.clean_frames(f, [F, L15], ["a", "b"])
    assert np.array_equal(out, f + 2) and [d.actions for d in made] == [[None, F], [None, L15]]
    single = MultiStreamCleaner(RecordingDecorruptor())
    single.clean_frames(f[:1], [None], ["only"])
    with pytest.raises(ConfigError, match="one stream"):
        single.clean_frames(f, [None, None], ["only", "other"])


# --- the observation transformer -----------------------------------------------------------


def rows(step: int, n: int) -> dict:
    rgb = np.stack([np.full((4, 5, 3), 10 * step + i, np.uint8) for i in range(n)])
    return {"rgb": torch.from_numpy(rgb), "depth": torch.zeros(n, 4, 5, 1)}


def test_transformer_makes_one_call_per_batch_with_a_batching_decorruptor():
    made = []

    def factory():
        made.append(BatchSpy())
        return made[-1]

    transformer = FlowDecObservationTransformer(factory, turn_unit=15)
    out = transformer(rows(0, 3))
    assert type(out["rgb"]) is torch.Tensor and out["rgb"].dtype == torch.uint8
    assert torch.equal(out["rgb"], rows(0, 3)["rgb"] + 1)
    for k in range(1, 4):
        transformer.record_step([1, 2, 3], [False, k == 2, False])
        transformer(rows(k, 3))
    (spy,) = made  # one decorruptor for every env
    assert len(spy.calls) == 4 and all(len(ids) == 3 for ids, _ in spy.calls)
    assert spy.actions_of(0) == [None, F, F, F]
    assert spy.actions_of(1) == [None, L15, None, L15]  # done at step 2: its row starts anew
    assert spy.resets == [[0, 1, 2], [1]]
    assert transformer.cleaner.batched and transformer.num_failures == 0
    assert all(env.decorruptor is spy for env in transformer.envs)
    numpy_out = FlowDecObservationTransformer(BatchSpy(delta=3), turn_unit=15)(
        {"rgb": rows(0, 2)["rgb"].numpy()}
    )
    assert isinstance(numpy_out["rgb"], np.ndarray) and np.all(numpy_out["rgb"][1] == 4)


def test_transformer_fail_open_per_row_and_per_env_counts():
    spy = BatchSpy(bad={1})
    transformer = FlowDecObservationTransformer(spy, turn_unit=15)
    out = transformer(rows(0, 3))
    expected = rows(0, 3)["rgb"] + 1
    expected[1] = rows(0, 3)["rgb"][1]  # the bad row is the caller's own
    assert torch.equal(out["rgb"], expected)
    assert [env.num_failures for env in transformer.envs] == [0, 1, 0]
    spy.bad = set()
    transformer.record_step([1, 1, 1])
    out = transformer(rows(1, 3))
    assert torch.equal(out["rgb"], rows(1, 3)["rgb"] + 1) and transformer.num_failures == 1
    with pytest.raises(DecorruptorError):
        FlowDecObservationTransformer(BatchSpy(bad={0}), turn_unit=15, strict=True)(rows(0, 2))


def test_transformer_resets_exactly_the_right_stream_on_reset_at_pause_and_resume():
    """habitat's VectorEnv (the stand-in) with auto-reset off: env 1 is done and reset_at, env 0
    is paused (rows shift), then resumed; each env keeps its own stream id throughout."""
    spy = BatchSpy()
    transformer = FlowDecObservationTransformer(spy, turn_unit=15)
    envs = transformer.attach(VectorEnv([FrameEnv(i, [f"e{i}"]) for i in range(3)], False))
    transformer(batch_obs(envs.reset()))
    outputs = envs.step([1, 2, 3])
    transformer(batch_obs([o[0] for o in outputs]))
    outputs = envs.step([1, 0, 3])  # env 1 stops: done
    observations = [o[0] for o in outputs]
    observations[1] = envs.reset_at(1)[0]
    transformer(batch_obs(observations))
    envs.pause_at(0)  # rows: env 1, env 2
    outputs = envs.step([2, 3])
    transformer(batch_obs([o[0] for o in outputs]))
    envs.resume_all()
    outputs = envs.step([1, 2, 3])
    transformer(batch_obs([o[0] for o in outputs]))
    assert [ids for ids, _ in spy.calls] == [[0, 1, 2], [0, 1, 2], [0, 1, 2], [1, 2], [0, 1, 2]]
    assert spy.resets == [[0, 1, 2], [1]]
    assert spy.actions_of(0) == [None, F, F, F]
    assert spy.actions_of(1) == [None, L15, None, L15, L15]
    assert spy.actions_of(2) == [None, R15, R15, R15, R15]


def test_transformer_rows_equal_single_streams_and_per_env_factories_still_work():
    """The real FlowDec: one batched call per batch gives each env's frames as a FlowDec per env
    (``batch=False``) does, within one uint8 level."""
    batched = FlowDecObservationTransformer(tiny_flowdec, turn_unit=15)
    per_env = FlowDecObservationTransformer(tiny_flowdec, turn_unit=15, batch=False)
    assert batched.cleaner is None  # nothing is built before the first batch
    for k in range(3):
        if k:
            for t in (batched, per_env):
                t.record_step([1, 2], [False, False])
        batch = {"rgb": torch.from_numpy(scenes(2, seed=10 + k))}
        a, b = batched(batch)["rgb"].numpy(), per_env(batch)["rgb"].numpy()
        assert levels_apart(a, b) <= 1, k
    assert batched.cleaner.batched and batched.cleaner.batch_calls == 3
    assert not per_env.cleaner.batched
    assert len({id(env.decorruptor) for env in per_env.envs}) == 2
    assert batched.envs[0].decorruptor.state(0).index == 2


# --- the gymnasium vector env --------------------------------------------------------------


class CountingEnv(gymnasium.Env):
    """Frame t of sub-env ``index`` is filled with 40 index + t; terminates after ``length``."""

    def __init__(self, index: int = 0, length: int = 2, as_dict: bool = False):
        self.index, self.length, self.as_dict = index, length, as_dict
        box = gymnasium.spaces.Box(0, 255, (4, 4, 3), np.uint8)
        self.observation_space = gymnasium.spaces.Dict({"rgb": box}) if as_dict else box
        self.action_space = gymnasium.spaces.Discrete(4)
        self.t = 0

    def _obs(self):
        frame = np.full((4, 4, 3), 40 * self.index + self.t, np.uint8)
        return {"rgb": frame} if self.as_dict else frame

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        return self._obs(), 0.0, self.t >= self.length, False, {}


def vector_env(lengths, mode=AutoresetMode.NEXT_STEP, as_dict=False):
    return SyncVectorEnv(
        [lambda i=i, n=n: CountingEnv(i, n, as_dict) for i, n in enumerate(lengths)],
        autoreset_mode=mode,
    )


def test_vector_env_one_call_per_step_and_next_step_autoreset():
    spy = BatchSpy()
    env = FlowDecVectorObservationWrapper(vector_env([2, 3]), spy, turn_unit=15)
    obs, _ = env.reset(seed=0)
    assert spy.full_resets == 1 and np.array_equal(obs, env.env.reset(seed=0)[0] + 1)
    for _ in range(4):
        obs, _, term, _, _ = env.step(np.array([1, 2]))
    # sub-env 0 ended at step 2: step 3 was its new episode's first frame (action None)
    assert spy.actions_of(0) == [None, F, F, None, F]
    assert spy.actions_of(1) == [None, L15, L15, L15, None]
    assert spy.resets == [[0], [1]]  # exactly the stream that restarted, each time
    assert len(spy.calls) == 5 and all(len(ids) == 2 for ids, _ in spy.calls)
    assert obs.dtype == np.uint8 and np.array_equal(obs[:, 0, 0, 0], [1 + 1, 40 + 0 + 1])


def test_vector_env_disabled_autoreset_masked_reset_dicts_and_checks():
    spy = BatchSpy(delta=2)
    env = FlowDecVectorObservationWrapper(
        vector_env([1, 5], AutoresetMode.DISABLED, as_dict=True), spy, turn_unit=30
    )
    first, _ = env.reset()
    assert set(first) == {"rgb"} and np.all(first["rgb"][1] == 40 + 2)
    stepped, _, term, _, _ = env.step(np.array([1, 1]))
    assert term.tolist() == [True, False]
    again, _ = env.reset(options={"reset_mask": np.array([True, False])})
    assert np.all(again["rgb"][0] == 0 + 2)  # sub-env 0's new episode, cleaned
    assert np.array_equal(again["rgb"][1], stepped["rgb"][1])  # sub-env 1 untouched
    assert spy.calls[-1] == ([0], [None]) and spy.resets == [[0]]
    env.step(np.array([2, 3]))
    assert spy.actions_of(0) == [None, F, None, AtomicAction.TURN_LEFT_30]
    assert spy.actions_of(1) == [None, F, AtomicAction.TURN_RIGHT_30]
    with pytest.raises(ConfigError, match="SAME_STEP|SameStep"):
        FlowDecVectorObservationWrapper(vector_env([2], AutoresetMode.SAME_STEP), spy, turn_unit=15)
    with pytest.raises(ConfigError):
        FlowDecVectorObservationWrapper(vector_env([2]), spy, turn_unit=15, action_to_atomic=3)


def test_vector_env_rows_match_single_stream_flowdec_and_fail_open():
    """Shared FlowDec over two sub-envs = one FlowDec per sub-env (within one level)."""

    def big(i, n):  # 16x16 frames the tiny FlowDec takes, distinct per sub-env
        return lambda: gymnasium.wrappers.TransformObservation(
            CountingEnv(i, n), lambda o, i=i: np.repeat(np.repeat(o, 4, 0), 4, 1) + 3 * i,
            gymnasium.spaces.Box(0, 255, (16, 16, 3), np.uint8),
        )  # fmt: skip

    envs = [SyncVectorEnv([big(0, 2), big(1, 9)]) for _ in range(2)]
    shared = FlowDecVectorObservationWrapper(envs[0], tiny_flowdec(), turn_unit=15)
    apart = FlowDecVectorObservationWrapper(envs[1], tiny_flowdec, turn_unit=15, batch=False)
    assert shared.cleaner.batched and not apart.cleaner.batched
    a, _ = shared.reset(seed=1)
    b, _ = apart.reset(seed=1)
    assert levels_apart(a, b) <= 1
    for _ in range(3):
        a = shared.step(np.array([1, 3]))[0]
        b = apart.step(np.array([1, 3]))[0]
        assert levels_apart(a, b) <= 1
    assert shared.cleaner.shared.state(0).index == 0  # sub-env 0 restarted at step 3
    assert shared.cleaner.shared.state(1).index == 3
    spy = BatchSpy(bad={1})
    env = FlowDecVectorObservationWrapper(vector_env([3, 3]), spy, turn_unit=15)
    obs, _ = env.reset()
    assert np.all(obs[0] == 1) and np.all(obs[1] == 40) and env.num_failures == 1
    assert env.cleaner.stream(1).num_failures == 1 and env.cleaner.stream(0).num_failures == 0


def test_a_failed_batch_of_one_is_not_retried():
    spy = BatchSpy(bad={"a"})
    cleaner = MultiStreamCleaner(spy)
    f = scenes(1)
    out = cleaner.clean_frames(f, [None], ["a"])
    assert np.array_equal(out, f) and len(spy.calls) == 1 and cleaner.row_fallbacks == 0
    assert cleaner.stream("a").num_failures == 1 and spy.resets == [["a"]]
