"""Small fakes for the harness tests: an env following the world contract, episodes, an agent.

The env is a flat plane with the goal a few metres ahead; its frames are a pattern that depends on
the pose, its depth a constant wall. The agent reads the frame (its brightness decides between
forward and a turn), so corruptions change what it does; with a seeded random draw now and then,
and an occasional unparsable output, results test the harness's seeding and counting.
Import paths ``test_harness_fakes:FakeEnv`` etc. work in worker processes too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from flowdec.actions import AtomicAction
from flowdec.decorruptor import Decorruptor


@dataclass(frozen=True)
class FakeEpisode:
    episode_id: str
    scene_id: str
    start_position: tuple[float, float, float]
    start_rotation: tuple[float, float, float, float]
    goals: tuple[dict, ...]
    instruction_text: str
    reference_path: tuple[tuple[float, float, float], ...]


def fake_episodes(split: str, num_episodes: int | None = None) -> list[FakeEpisode]:
    """Deterministic episodes: the goal 1-2.5 m straight ahead of the start."""
    n = 6 if num_episodes is None else num_episodes
    out = []
    for i in range(n):
        start = (0.5 * i, 0.0, 0.0)
        goal = (0.5 * i, 0.0, 1.0 + 0.25 * (i % 7))
        ref = tuple((start[0], 0.0, z) for z in np.linspace(start[2], goal[2], 4))
        out.append(
            FakeEpisode(
                episode_id=str(100 + i),
                scene_id=f"fake-{i % 2:05d}",
                start_position=start,
                start_rotation=(0.0, 0.0, 0.0, 1.0),
                goals=({"position": goal, "radius": 0.5},),
                instruction_text=f"walk forward to the goal number {i}",
                reference_path=ref,
            )
        )
    return out


class FakeEnv:
    """Follows the world contract's VLNEnv interface, with tiny frames and no rendering."""

    def __init__(self, frame_size: int = 16, turn_unit: int = 15, max_steps: int = 30):
        self.frame_size = frame_size
        self.turn_unit = turn_unit
        self.max_steps = max_steps
        f = frame_size / 2.0
        self.intrinsics = np.array([[f, 0, f - 0.5], [0, f, f - 0.5], [0, 0, 1.0]])
        self.episode = None
        self.closed = False

    def reset(self, episode: FakeEpisode) -> dict:
        self.episode = episode
        self.position = np.array(episode.start_position, dtype=np.float64)
        self.heading = 0.0
        self.episode_over = False
        self.called_stop = False
        self.steps = 0
        self.path = [self.position.copy()]
        return self._obs()

    def step(self, action: AtomicAction) -> dict:
        if self.episode_over:
            raise RuntimeError("episode is over")
        if action is AtomicAction.STOP:
            self.called_stop = True
            self.episode_over = True
        elif action is AtomicAction.FORWARD_25:
            self.position = self.position + 0.25 * np.array(
                [-math.sin(self.heading), 0.0, math.cos(self.heading)]
            )
        else:
            if abs(action.turn_deg) != self.turn_unit:
                raise ValueError(f"turn unit is {self.turn_unit}, got {action}")
            self.heading += math.radians(action.turn_deg)
        self.steps += 1
        if self.steps >= self.max_steps:
            self.episode_over = True
        self.path.append(self.position.copy())
        return self._obs()

    def geodesic_distance(self, position=None) -> float:
        p = self.position if position is None else np.asarray(position)
        goal = np.asarray(self.episode.goals[0]["position"])
        return float(np.linalg.norm(goal - p))

    def _obs(self) -> dict:
        s = self.frame_size
        yy, xx = np.mgrid[0:s, 0:s]
        phase = self.heading * 4.0 + self.position[2] * 3.0
        d = self.geodesic_distance()
        base = 60 + 140 * max(0.0, 1.0 - d / 3.0) * (abs(math.cos(self.heading)) ** 4)
        r = (base + 40 * np.sin(xx / 3.0 + phase)).clip(0, 255)
        g = np.full((s, s), base).clip(0, 255)
        b = (base + 40 * np.cos(yy / 4.0 - phase)).clip(0, 255)
        rgb = np.stack([r, g, b], axis=-1).astype(np.uint8)
        pose = np.eye(4)
        pose[:3, 3] = self.position
        c, si = math.cos(self.heading), math.sin(self.heading)
        pose[:3, :3] = np.array([[c, 0, -si], [0, 1, 0], [si, 0, c]]) @ np.diag([1, -1, 1])
        return {
            "rgb": rgb,
            "depth": np.full((s, s), 2.0, dtype=np.float32),
            "pose": pose,
            "instruction": {"text": self.episode.instruction_text},
        }

    def close(self) -> None:
        self.closed = True


class FakeAgent:
    """A NaVid-signature agent whose action depends on the frame it is shown."""

    def __init__(self, turn_unit: int = 15, seed: int = 0, noise: float = 0.15):
        self.turn_unit = turn_unit
        self.noise = noise
        self.rng = np.random.default_rng(seed)
        self.history: list[np.ndarray] = []
        self.num_unparsable = 0

    def seed(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        self.history = []

    def act(self, observations: dict, info: dict, episode_id: str) -> dict:
        frame = observations["rgb"]
        self.history.append(frame)
        green = float(frame[..., 1].mean())
        draw = self.rng.random()
        if draw < 0.05:
            self.num_unparsable += 1
            return {"action": int(self.rng.integers(1, 4))}
        if draw < self.noise:
            return {"action": int(self.rng.integers(1, 4))}
        if green > 185:
            return {"action": 0}
        return {"action": 1 if green > 90 else 2}


def fake_agent(env, turn_unit: int = 15, seed: int = 0, **kwargs) -> FakeAgent:
    return FakeAgent(turn_unit=turn_unit, seed=seed, **kwargs)


class Darken(Decorruptor):
    """A decorruptor that changes frames (halves them), to tell wrapped from unwrapped."""

    name = "darken"

    def __init__(self, device: str = "cpu"):
        self.calls = 0

    def _decorrupt(self, frame, action):
        self.calls += 1
        return (frame // 2).astype(np.uint8)


class RecordActions(Decorruptor):
    """Identity that records the action of every frame it is given."""

    name = "record-actions"

    def __init__(self, device: str = "cpu"):
        self.actions = []

    def _decorrupt(self, frame, action):
        self.actions.append(action)
        return frame


class FakeFilter(Decorruptor):
    """Identity that keeps FlowDec-style per-frame stats: the "c3 pass" runs on every frame
    with an action, w = frame index."""

    name = "fake-filter"

    def __init__(self, device: str = "cpu"):
        self.history = []

    def _decorrupt(self, frame, action):
        i = len(self.history)
        self.history.append(SimpleNamespace(w=None if action is None else float(i),
                                            c3_ran=action is not None, fused=False))  # fmt: skip
        return frame

    def pop_history(self):
        out, self.history = self.history, []
        return out


def test_fake_env_follows_the_contract():
    env = FakeEnv(frame_size=16)
    ep = fake_episodes("val_unseen", 1)[0]
    obs = env.reset(ep)
    assert obs["rgb"].shape == (16, 16, 3) and obs["rgb"].dtype == np.uint8
    assert obs["depth"].shape == (16, 16) and obs["depth"].dtype == np.float32
    assert obs["pose"].shape == (4, 4)
    d0 = env.geodesic_distance()
    env.step(AtomicAction.FORWARD_25)
    assert env.geodesic_distance() == pytest_approx(d0 - 0.25)
    env.step(AtomicAction.STOP)
    assert env.episode_over and env.called_stop and len(env.path) == 3


def pytest_approx(x):
    import pytest

    return pytest.approx(x, abs=1e-9)


def missing_agent(env, turn_unit: int = 15, seed: int = 0):
    """An agent whose checkpoint is not there (for the demo's fallback)."""
    from flowdec.errors import CheckpointError

    raise CheckpointError("fake agent checkpoint /nowhere/model.safetensors does not exist")


def missing_weights(device: str = "cpu"):
    """A decorruptor whose weights are not there (for the demo's fallback)."""
    from flowdec.errors import CheckpointError

    raise CheckpointError("fake model folder /nowhere does not exist")


def untrained_flowdec(
    device: str = "cpu", temporal: bool = True, steps: int = 2, frame_size: int = 32
):
    """FlowDec with random weights and synthetic centroids for ``frame_size`` frames: real code
    paths, tiny and fast."""
    from flowdec.centroids import ActionCentroids
    from flowdec.codec import LatentCodec, default_codec_config
    from flowdec.filter import FlowDec, FlowDecConfig
    from flowdec.velocity import VelocityNet, VelocityNetConfig

    codec = LatentCodec.from_config(default_codec_config(), seed=0)
    net = VelocityNet(
        VelocityNetConfig(
            latent_channels=codec.latent_channels,
            block_out_channels=(16, 16),
            norm_num_groups=8,
            attention=False,
        ),
        seed=0,
    )
    centroids = None
    if temporal:
        centroids = ActionCentroids()
        rng = np.random.default_rng(0)
        for a in AtomicAction:
            shape = codec.latent_shape((frame_size, frame_size))
            centroids.update(a, rng.normal(size=(4, *shape)))
    config = FlowDecConfig(steps=steps, temporal_filter=temporal, device=device, w_theta=0.0)
    return FlowDec(codec, net, centroids, config)


#: LMAgentConfig fields of a tiny LM agent (shared with tests/test_lm_agent.py)
TINY_LM_AGENT = dict(
    frame_size=32,
    vision_channels=(8, 16, 16, 32),
    current_grid=2,
    history_grid=1,
    max_history=4,
    d_model=32,
    n_layer=1,
    n_head=2,
    max_answer_tokens=10,
)


def save_tiny_lm_agent(folder, seed: int = 0, **changes) -> None:
    """An untrained, tiny LM agent checkpoint (the harness loads it as ``lm-agent``)."""
    import torch

    from policies.lm_agent import LMAgentConfig, LMNavModel, build_tokenizer, save_checkpoint

    config = LMAgentConfig(**(TINY_LM_AGENT | changes))
    torch.manual_seed(seed)
    model = LMNavModel(config, build_tokenizer(["walk forward to the goal number 1"]))
    save_checkpoint(model, folder)
