"""One contract over every registered decorruptor: shape and dtype kept, two instances built alike
give the same episode, temporal context accepted. A learned built-in pointed at a missing folder
says how to train one."""

import numpy as np
import pytest

from flowdec import AtomicAction, CheckpointError
from flowdec.decorruptor import DECORRUPTORS


def _episode(decorruptor, frames):
    decorruptor.reset()
    actions = [None, AtomicAction.FORWARD_25, AtomicAction.TURN_LEFT_15]
    return [decorruptor.decorrupt(f, a) for f, a in zip(frames, actions, strict=True)]


@pytest.mark.parametrize("name", sorted(DECORRUPTORS.names()))
def test_registered_decorruptor_contract(name):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for _ in range(3)]
    first = _episode(DECORRUPTORS.get(name)(), frames)
    again = _episode(DECORRUPTORS.get(name)(), frames)
    for out, frame in zip(first, frames, strict=True):
        assert out.shape == frame.shape and out.dtype == np.uint8
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("name", ["dec-dpm", "flowdec", "flowdec-c1"])
def test_learned_builtin_without_weights_explains_how_to_train(name, tmp_path):
    with pytest.raises(CheckpointError, match="train"):
        DECORRUPTORS.get(name)(path=tmp_path / "missing")


@pytest.mark.parametrize("name", sorted(DECORRUPTORS.names()))
def test_two_streams_at_once_give_each_its_single_stream_episode(name):
    """Issue 21: two streams through a MultiStreamCleaner, the stream of interest in row 1 then
    row 0, get the episode ``decorrupt`` gives (within one uint8 level): in one batched call per
    step for a MultiStreamDecorruptor, else with one instance per stream, row by row."""
    from flowdec import MultiStreamDecorruptor
    from flowdec.stream import MultiStreamCleaner

    factory = DECORRUPTORS.get(name)
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for _ in range(3)]
    other = [rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for _ in range(3)]
    alone = _episode(factory(), frames)
    cleaner = MultiStreamCleaner(factory, strict=True)
    assert cleaner.batched == isinstance(cleaner.stream("mine").decorruptor, MultiStreamDecorruptor)
    actions = [None, AtomicAction.FORWARD_25, AtomicAction.TURN_LEFT_15]
    for t, (f, g, a) in enumerate(zip(frames, other, actions, strict=True)):
        rows, ids = ([g, f], ["other", "mine"]) if t % 2 == 0 else ([f, g], ["mine", "other"])
        turn = None if t == 0 else AtomicAction.TURN_RIGHT_15
        acts = [turn, a] if t % 2 == 0 else [a, turn]
        out = cleaner.clean_frames(np.stack(rows), acts, ids)
        assert np.abs(out[ids.index("mine")].astype(int) - alone[t]).max() <= 1, t
    assert cleaner.batch_calls == (3 if cleaner.batched else 0)
