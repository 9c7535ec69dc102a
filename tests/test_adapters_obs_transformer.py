"""habitat-baselines style observation transformer: per-env decorruptors, batch in, batch out."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from adapters.obs_transformer import FlowDecObservationTransformer
from flowdec import AtomicAction, ConfigError, FrameError, IdentityDecorruptor
from policies.mocks import RecordingDecorruptor

F = AtomicAction.FORWARD_25
L15, R15 = AtomicAction.TURN_LEFT_15, AtomicAction.TURN_RIGHT_15


class Factory:
    def __init__(self, **kwargs):
        self.kwargs = kwargs
        self.made: list[RecordingDecorruptor] = []

    def __call__(self) -> RecordingDecorruptor:
        self.made.append(RecordingDecorruptor(**self.kwargs))
        return self.made[-1]


def batch(step: int, n: int = 2, tensor: bool = True):
    rgb = np.stack([np.full((4, 5, 3), 10 * step + i, np.uint8) for i in range(n)])
    depth = np.zeros((n, 4, 5, 1), np.float32)
    if tensor:
        return {"rgb": torch.from_numpy(rgb), "depth": torch.from_numpy(depth)}
    return {"rgb": rgb, "depth": depth}


def test_batches_and_per_env_actions_across_a_multi_step_action():
    factory = Factory(delta=1)
    transformer = FlowDecObservationTransformer(factory, turn_unit=15)
    first = batch(0)
    out = transformer(first)
    assert out is not first and out["depth"] is first["depth"]
    assert out["rgb"].dtype == torch.uint8 and out["rgb"].shape == first["rgb"].shape
    assert torch.equal(out["rgb"], first["rgb"] + 1)
    assert torch.equal(first["rgb"], batch(0)["rgb"])  # input batch untouched
    # env 0 runs a queued "forward 75 cm"; env 1 turns, then its episode ends
    steps = [([1, 2], [False, False]), ([1, 3], [False, True]), ([1, 2], [False, False])]
    for k, (actions, dones) in enumerate(steps, start=1):
        transformer.record_step(torch.tensor(actions).view(-1, 1), dones)
        out = transformer(batch(k))
        assert torch.equal(out["rgb"], batch(k)["rgb"] + 1)
    env0, env1 = factory.made
    assert env0.actions == [None, F, F, F]
    assert env1.actions == [None, L15, None, L15]  # the done env restarted with action None
    assert env0.num_resets == 1 and env1.num_resets == 2


def test_numpy_batches_and_missing_record_step():
    factory = Factory()
    transformer = FlowDecObservationTransformer(factory, turn_unit=30)
    out = transformer(batch(0, n=3, tensor=False))
    assert isinstance(out["rgb"], np.ndarray) and np.all(out["rgb"][2] == 3)
    transformer(batch(1, n=3, tensor=False))  # no record_step: action unknown
    assert [d.actions for d in factory.made] == [[None, None]] * 3
    with pytest.raises(ConfigError):
        transformer.record_step([1, 1], [False, False, False])


def test_fail_open_per_row_and_strict():
    factory = Factory(fail_at={1})
    transformer = FlowDecObservationTransformer(factory, turn_unit=15)
    transformer(batch(0))
    transformer.record_step([1, 1])
    out = transformer(batch(1))
    assert torch.equal(out["rgb"], batch(1)["rgb"])  # both rows failed at call 1: raw
    assert transformer.num_failures == 2 and isinstance(transformer.last_error, RuntimeError)
    strict = FlowDecObservationTransformer(Factory(fail_at={0}), turn_unit=15, strict=True)
    with pytest.raises(RuntimeError):
        strict(batch(0))


def test_instance_for_one_env_only_and_checks():
    transformer = FlowDecObservationTransformer(RecordingDecorruptor(), turn_unit=15)
    assert torch.equal(transformer(batch(0, n=1))["rgb"], batch(0, n=1)["rgb"] + 1)
    with pytest.raises(ConfigError, match="factory"):
        transformer(batch(1, n=2))
    with pytest.raises(FrameError):
        transformer({"depth": torch.zeros(1, 2, 2, 1)})
    with pytest.raises(FrameError):
        transformer({"rgb": torch.zeros(2, 2, 3, dtype=torch.uint8)})
    with pytest.raises(TypeError):
        FlowDecObservationTransformer(42, turn_unit=15)  # type: ignore[arg-type]
    space = object()
    assert transformer.transform_observation_space(space) is space


def test_from_config():
    transformer = FlowDecObservationTransformer.from_config(
        {"decorruptor": "identity", "turn_unit": 30}
    )
    out = transformer(batch(0))
    assert torch.equal(out["rgb"], batch(0)["rgb"])
    assert all(isinstance(env.decorruptor, IdentityDecorruptor) for env in transformer.envs)
    transformer = FlowDecObservationTransformer.from_config(
        {
            "decorruptor": "policies.mocks:RecordingDecorruptor",
            "decorruptor_kwargs": {"delta": 4},
            "turn_unit": 15,
        }
    )
    assert torch.equal(transformer(batch(0))["rgb"], batch(0)["rgb"] + 4)
    with pytest.raises(ConfigError):
        FlowDecObservationTransformer.from_config({"decorruptor": "identity"})
    with pytest.raises(ConfigError, match="unknown"):
        FlowDecObservationTransformer.from_config({"turn_unit": 15, "decorrupter": "identity"})
    # the decorruptor defaults to the shipped FlowDec
    assert FlowDecObservationTransformer.from_config({"turn_unit": 15}).turn_unit == 15


def test_from_config_shares_one_batching_decorruptor_unless_batch_streams_is_off():
    from flowdec import MultiStreamDecorruptor
    from flowdec.decorruptor import DECORRUPTORS

    class Batching(MultiStreamDecorruptor):
        made = 0

        def __init__(self):
            Batching.made += 1

        def _decorrupt_batch(self, frames, actions, stream_ids):
            return frames.copy()

    DECORRUPTORS.register("test-batching", Batching)
    try:
        shared = FlowDecObservationTransformer.from_config(
            {"decorruptor": "test-batching", "turn_unit": 15}
        )
        shared(batch(0, n=3))
        assert shared.cleaner.batched and Batching.made == 1
        assert len({id(env.decorruptor) for env in shared.envs}) == 1
        apart = FlowDecObservationTransformer.from_config(
            {"decorruptor": "test-batching", "turn_unit": 15, "batch_streams": False}
        )
        apart(batch(0, n=3))
        assert not apart.cleaner.batched and Batching.made == 4
    finally:
        DECORRUPTORS.unregister("test-batching")
