"""flowdec.config: one mechanism for the config dataclasses (keys, types, saved files, runtime)."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

import pytest

from flowdec.augment import CorruptionConfig
from flowdec.baselines.classical import BilateralConfig, MedianConfig, NLMConfig
from flowdec.baselines.dpm import DPMConfig
from flowdec.codec import CodecConfig
from flowdec.config import RUNTIME, ConfigBase, runtime
from flowdec.errors import ConfigError
from flowdec.filter import FlowDecConfig
from flowdec.velocity import VelocityNetConfig
from policies.lm_agent.config import LMAgentConfig

CONFIGS = (
    FlowDecConfig,
    VelocityNetConfig,
    CodecConfig,
    DPMConfig,
    LMAgentConfig,
    NLMConfig,
    BilateralConfig,
    MedianConfig,
    CorruptionConfig,
)


@dataclass(frozen=True)
class Toy(ConfigBase):
    size: int = 3
    rate: float = 0.5
    name: str = "toy"
    sides: tuple[int, ...] = (1, 2)
    limit: int | None = None
    on: bool = True
    device: str = runtime("cpu")
    extra: dict = field(default_factory=dict, metadata=RUNTIME)

    def __post_init__(self) -> None:
        self.check_types()


@pytest.mark.parametrize("cls", CONFIGS)
def test_every_config_round_trips_and_refuses_unknown_keys(cls):
    default = cls()
    data = json.loads(json.dumps(default.to_dict()))
    assert cls.from_dict(data) == default
    assert cls.from_dict(json.loads(json.dumps(default.to_dict(saved=True))), saved=True) == default
    with pytest.raises(ConfigError, match=rf"unknown {cls.__name__} keys \['bogus'\]"):
        cls.from_dict({**data, "bogus": 1})


@pytest.mark.parametrize("cls", CONFIGS)
def test_every_config_refuses_wrong_types(cls):
    data = cls().to_dict()
    name = next(k for k, v in data.items() if isinstance(v, int) and not isinstance(v, bool))
    with pytest.raises(ConfigError, match=f"{cls.__name__}.{name}"):
        cls.from_dict({**data, name: "abc"})
    flag = next((k for k, v in data.items() if isinstance(v, bool)), None)
    if flag is not None:
        with pytest.raises(ConfigError, match=flag):
            cls.from_dict({**data, flag: "false"})  # was True: a non-empty string


@pytest.mark.parametrize("cls", CONFIGS)
def test_saved_files_must_state_every_model_setting(cls):
    data = cls().to_dict(saved=True)
    later = {f.name for f in dataclasses.fields(cls) if f.metadata.get("added_later")}
    for key in set(data) - later:  # added-later settings: their own test below
        with pytest.raises(ConfigError, match=rf"missing \['{key}'\]"):
            cls.from_dict({k: v for k, v in data.items() if k != key}, saved=True)


def test_types_are_normalised_and_checked():
    t = Toy.from_dict({"size": 4, "rate": 1, "sides": [3, 4], "limit": None})
    assert t.rate == 1.0 and isinstance(t.rate, float) and t.sides == (3, 4)
    bad_values = [
        {"size": True},
        {"size": 1.5},
        {"rate": "x"},
        {"rate": float("nan")},
        {"sides": [1, "2"]},
        {"sides": 3},
        {"limit": "none"},
        {"on": 1},
        {"name": 3},
    ]
    for bad in bad_values:
        with pytest.raises(ConfigError, match="Toy"):
            Toy.from_dict(bad)
    with pytest.raises(ConfigError, match="JSON object"):
        Toy.from_dict([1, 2])  # type: ignore[arg-type]


def test_runtime_fields_stay_out_of_saved_files_and_are_ignored_in_old_ones():
    assert Toy.runtime_fields() == {"device", "extra"}
    assert set(Toy(device="cuda").to_dict(saved=True)) == {
        "size", "rate", "name", "sides", "limit", "on"
    }  # fmt: skip
    saved = Toy().to_dict(saved=True)
    assert Toy.from_dict({**saved, "device": "cuda:7"}, saved=True).device == "cpu"
    runtime_names = {"device", "dtype", "history_size", "max_streams", "frozen_graphs"}
    # a process's choices, not the model's: old folders lack them, saved ones leave them out
    runtime_names |= {"upsample", "backend", "glue_threads", "decoder"}
    assert FlowDecConfig.runtime_fields() == runtime_names


def test_a_model_setting_added_later_is_saved_and_old_files_get_its_old_behaviour():
    config = FlowDecConfig(canonicalise="contrast", w_theta=1.5)
    saved = config.to_dict(saved=True)
    assert saved["canonicalise"] == "contrast"  # the model was trained with it: it is saved
    assert FlowDecConfig.from_dict(saved, saved=True).canonicalise == "contrast"
    old = {k: v for k, v in saved.items() if k != "canonicalise"}  # a folder from before it
    assert FlowDecConfig.from_dict(old, saved=True).canonicalise == "none"
    with pytest.raises(ConfigError, match="missing"):  # other settings stay required
        FlowDecConfig.from_dict({k: v for k, v in old.items() if k != "w_theta"}, saved=True)
    scaled = FlowDecConfig(noise_scale=0.0).to_dict(saved=True)
    assert FlowDecConfig.from_dict(scaled, saved=True).noise_scale == 0.0
    before = {k: v for k, v in scaled.items() if k != "noise_scale"}
    assert FlowDecConfig.from_dict(before, saved=True).noise_scale == 1.0  # the paper's draw
    veiled = FlowDecConfig(veil_correction=True).to_dict(saved=True)
    assert FlowDecConfig.from_dict(veiled, saved=True).veil_correction is True
    no_veil = {k: v for k, v in veiled.items() if k != "veil_correction"}
    assert FlowDecConfig.from_dict(no_veil, saved=True).veil_correction is False


def test_replace_checks_again_and_nested_configs_build_from_dicts():
    with pytest.raises(ConfigError, match="unknown"):
        Toy().replace(sizes=3)
    with pytest.raises(ConfigError, match="size"):
        Toy().replace(size="3")
    dpm = DPMConfig.from_dict({"unet": {**VelocityNetConfig().to_dict(), "latent_channels": 8}})
    assert isinstance(dpm.unet, VelocityNetConfig) and dpm.unet.latent_channels == 8
    with pytest.raises(ConfigError, match="unknown VelocityNetConfig keys"):
        DPMConfig.from_dict({"unet": {"bogus": 1}})
