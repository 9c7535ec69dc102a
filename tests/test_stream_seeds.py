"""Streams with seeds of their own: ``reset_streams(ids, seeds)`` on FlowDec and Dec-DPM.

Streams that share a decorruptor share its episode seed, so at the same frame index they draw the
same start noise: a benchmark batching 128 pairs then measures one noise draw, not 128. A seed of
its own per stream makes each stream's draw what a decorruptor of its own, reset to that seed,
would give, whatever the batch.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_batched_streams import C, levels_apart, scenes, tiny_codec, tiny_flowdec

from flowdec import AtomicAction
from flowdec.baselines.dpm import DecDPM, DPMConfig, DPMModel
from flowdec.errors import ConfigError
from flowdec.velocity import VelocityNetConfig

F = AtomicAction.FORWARD_25


def tiny_dpm() -> DecDPM:
    unet = VelocityNetConfig(
        latent_channels=C, block_out_channels=(8, 16), attention=False, norm_num_groups=8
    )
    config = DPMConfig(unet=unet, num_train_timesteps=20, num_inference_steps=2)
    return DecDPM(DPMModel(config, seed=0), tiny_codec())


@pytest.mark.parametrize("make", [tiny_flowdec, tiny_dpm], ids=["flowdec", "dec-dpm"])
def test_a_stream_with_its_own_seed_draws_what_its_own_decorruptor_would(make):
    frames = scenes(2, seed=3)
    same = np.stack([frames[0], frames[0]])  # one frame on two streams
    shared = make()
    out = shared.decorrupt_batch(same, [None, None], ["a", "b"])
    assert levels_apart(out[0], out[1]) <= 1  # one episode seed: one draw for both

    shared.reset_streams(["a", "b"], seeds=[11, 12])
    out = shared.decorrupt_batch(same, [None, None], ["a", "b"])
    assert levels_apart(out[0], out[1]) > 1  # two draws
    for row, seed in enumerate((11, 12)):
        alone = make()
        alone.reset(seed=seed)
        assert levels_apart(out[row], alone.decorrupt(frames[0])) <= 1

    # the next frame of the episode keeps the stream's seed
    nxt = np.stack([frames[1], frames[1]])
    out = shared.decorrupt_batch(nxt, [F, F], ["a", "b"])
    alone = make()
    alone.reset(seed=11)
    alone.decorrupt(frames[0])
    assert levels_apart(out[0], alone.decorrupt(frames[1], F)) <= 1

    # end_stream forgets one stream's seed, reset() every stream's
    shared.end_stream("b")
    assert shared.stream_seed("b", -1) == -1 and shared.stream_seed("a", -1) == 11
    shared.reset()
    assert shared.stream_seed("a", -1) == -1
    out = shared.decorrupt_batch(same, [None, None], ["a", "b"])
    assert levels_apart(out[0], out[1]) <= 1


def test_stream_seeds_are_checked_and_bounded():
    fd = tiny_flowdec()
    with pytest.raises(ConfigError, match="one seed per stream"):
        fd.reset_streams(["a", "b"], seeds=[1])
    for bad in (-1, 2**63, 1.5, True, "7"):
        with pytest.raises(ConfigError, match="stream seeds"):
            fd.reset_streams(["a"], seeds=[bad])
    fd.reset_streams(["a"], seeds=[np.int64(5)])
    assert fd.stream_seed("a", 0) == 5
    fd.max_stream_seeds = 3
    fd.reset_streams(list("bcd"), seeds=[1, 2, 3])
    assert fd.stream_seed("a", -1) == -1  # the least recently set was dropped
    assert [fd.stream_seed(s, -1) for s in "bcd"] == [1, 2, 3]


def test_noise_scale_zero_makes_the_output_independent_of_the_draw():
    frames = scenes(2, seed=5)
    outs = []
    for seed in (0, 1):
        fd = tiny_flowdec()
        fd.config = fd.config.replace(noise_scale=0.0)  # read at every draw
        fd.reset(seed=seed)
        outs.append(fd.decorrupt_batch(frames, None, ["a", "b"]))
    assert levels_apart(outs[0], outs[1]) <= 1
    drawn = [tiny_flowdec() for _ in range(2)]
    for seed, fd in enumerate(drawn):
        fd.reset(seed=seed)
    assert levels_apart(drawn[0].decorrupt(frames[0]), drawn[1].decorrupt(frames[0])) > 1
    assert "noise_scale=1" in repr(fd)


@pytest.mark.parametrize("bad", [-0.1, 1.5, float("nan")])
def test_noise_scale_outside_0_1_is_refused(bad):
    from flowdec.filter import FlowDecConfig

    with pytest.raises(ConfigError, match="noise_scale"):
        FlowDecConfig(noise_scale=bad)
