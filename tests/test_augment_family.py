"""Family-aware training corruptions and the training protocols."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from flowdec.augment import CorruptionConfig
from flowdec.augment_family import FAMILY_BRANCHES, FamilyCorruptionConfig, FamilyCorruptor
from flowdec.errors import ConfigError, FrameError
from flowdec.training.protocols import PROTOCOLS, make_corruptor, parse_family_settings

SIZE = 32
ROOT = Path(__file__).resolve().parents[1]
PROB_FIELDS = (
    "p_clean",
    "p_held_out",
    "p_haze",
    "p_snow",
    "p_photometric",
    "p_sensor_noise",
    "p_compression",
    "p_blur",
)


def _frames(seed: int, b: int = 12) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(b, 3, 1, 1, generator=g)
    ramp = torch.linspace(0, 1, SIZE).view(1, 1, 1, SIZE)
    return (0.6 * base + 0.4 * ramp * torch.rand(b, 3, SIZE, SIZE, generator=g)).clamp(0, 1)


def _only(branch: str, **extra) -> FamilyCorruptor:
    probs = dict.fromkeys(PROB_FIELDS, 0.0)
    probs[f"p_{branch}"] = 1.0
    held = CorruptionConfig(num_fractals=4)
    return FamilyCorruptor(FamilyCorruptionConfig(**probs, held_out=held, **extra), seed=0)


@pytest.fixture(scope="module")
def corruptor() -> FamilyCorruptor:
    return FamilyCorruptor(FamilyCorruptionConfig(held_out=CorruptionConfig(num_fractals=4)))


def test_same_seed_same_output_other_seed_other_output(corruptor):
    cur, prev = _frames(0), _frames(1)
    a = corruptor.corrupt_pair(cur, prev, torch.Generator().manual_seed(5))
    b = corruptor.corrupt_pair(cur, prev, torch.Generator().manual_seed(5))
    c = corruptor.corrupt_pair(cur, prev, torch.Generator().manual_seed(6))
    assert torch.allclose(a[0], b[0], atol=1e-6) and torch.allclose(a[1], b[1], atol=1e-6)
    assert (a[0] - c[0]).abs().max() > 0.05


@pytest.mark.parametrize("branch", [b for b in FAMILY_BRANCHES if b != "clean"])
def test_each_branch_changes_frames_alike_for_current_and_previous(branch):
    x = _frames(2, b=8)
    out = _only(branch, p_compound=0.0).corrupt_pair_with_info(
        x, x.clone(), torch.Generator().manual_seed(3)
    )
    assert (out.branch == FAMILY_BRANCHES.index(branch)).all()
    # one draw per sample: identical frames in give (nearly) identical frames out
    assert (out.current - out.previous).abs().max() < 1e-5
    changed = (out.current - x).abs().flatten(1).amax(1) > 2 / 255
    # the held-out recipe has a clean branch of its own and PixMix draws of zero rounds
    assert changed.float().mean() >= (0.5 if branch == "held_out" else 0.75)
    assert float(out.current.min()) >= 0 and float(out.current.max()) <= 1


def test_clean_branch_is_the_identity():
    x = _frames(4)
    y = _only("clean").corrupt(x, torch.Generator().manual_seed(0))
    assert torch.allclose(x, y, atol=1e-7)


def test_haze_lowers_contrast_and_lifts_dark_pixels():
    x = _frames(5, b=16) * 0.5  # dark frames
    y = _only("haze", p_compound=0.0).corrupt(x, torch.Generator().manual_seed(1))
    assert float(y.std(dim=(1, 2, 3)).mean()) < float(x.std(dim=(1, 2, 3)).mean())
    assert float(y.mean()) > float(x.mean())


def test_snow_only_brightens():
    x = _frames(6, b=16)
    y = _only("snow", p_compound=0.0).corrupt(x, torch.Generator().manual_seed(2))
    assert float((y - x).min()) > -0.35  # the whitening veil greys bright colours a little
    assert float((y - x).mean()) > 0.02


def _saturation(x: torch.Tensor) -> float:
    return float((x.amax(dim=1) - x.amin(dim=1)).mean())


def test_snow_gain_brightens_and_desaturation_greys():
    x = _frames(6, b=16)
    veil = {"snow_veil": (0.5, 0.5), "snow_density": (0.0, 0.0), "p_compound": 0.0}

    def run(**extra) -> torch.Tensor:
        return _only("snow", **veil, **extra).corrupt(x, torch.Generator().manual_seed(3))

    plain = run(snow_gain=(1.0, 1.0), snow_desaturation=(0.0, 0.0))
    assert (
        float(run(snow_gain=(1.4, 1.4), snow_desaturation=(0.0, 0.0)).mean())
        > float(plain.mean()) + 0.05
    )
    assert _saturation(run(snow_gain=(1.0, 1.0), snow_desaturation=(0.8, 0.8))) < 0.5 * (
        _saturation(plain)
    )


def test_a_fixed_snow_setting_keeps_the_random_stream():
    """A degenerate range draws nothing: the default snow (colour share 0.4, no gain) is the same
    draw for draw as before the settings existed, and drawing a range does change it."""
    x = _frames(6, b=8)
    fixed = _only("snow", p_compound=0.0, snow_gain=(1.2, 1.2))
    ranged = _only("snow", p_compound=0.0, snow_gain=(1.2, 1.3))
    g1, g2 = torch.Generator().manual_seed(4), torch.Generator().manual_seed(4)
    fixed.corrupt(x, g1)
    ranged.corrupt(x, g2)
    assert int(torch.randint(1 << 30, (1,), generator=g1)) != int(
        torch.randint(1 << 30, (1,), generator=g2)
    )
    g3 = torch.Generator().manual_seed(4)
    _only("snow", p_compound=0.0).corrupt(x, g3)
    g4 = torch.Generator().manual_seed(4)
    fixed.corrupt(x, g4)
    assert int(torch.randint(1 << 30, (1,), generator=g3)) == int(
        torch.randint(1 << 30, (1,), generator=g4)
    )


def test_family_settings_parse_and_reach_the_description():
    settings = parse_family_settings(["p_snow=0.2", "p_held_out=0.13", "snow_veil=0,0.8"])
    assert settings == {"p_snow": 0.2, "p_held_out": 0.13, "snow_veil": (0.0, 0.8)}
    assert parse_family_settings(["jpeg_quality=10,50"]) == {"jpeg_quality": (10, 50)}
    _, description = make_corruptor(
        "family-aware", held_out=CorruptionConfig(num_fractals=2), family=settings
    )
    assert description["config"]["p_snow"] == 0.2
    assert tuple(description["config"]["snow_veil"]) == (0.0, 0.8)
    for bad, match in (
        (["nope=1"], "unknown family setting"),
        (["p_snow"], "KEY=VALUE"),
        (["snow_veil=0.5"], "takes 2"),
        (["p_snow=lots"], "is not float"),
        (["held_out=1"], "unknown family setting"),
    ):
        with pytest.raises(ConfigError, match=match):
            parse_family_settings(bad)
    with pytest.raises(ConfigError, match="sum to 1"):
        make_corruptor("family-aware", family={"p_snow": 0.5})
    with pytest.raises(ConfigError, match="need the family-aware protocol"):
        make_corruptor("held-out", family={"p_snow": 0.2})
    with pytest.raises(ConfigError, match="snow_gain"):
        FamilyCorruptionConfig(snow_gain=(0.5, 1.0))
    with pytest.raises(ConfigError, match="snow_desaturation"):
        FamilyCorruptionConfig(snow_desaturation=(0.0, 1.5))


def test_corruptions_scale_with_the_frame_size():
    small = _only("blur", p_compound=0.0)
    x = _frames(7, b=4)
    big = torch.nn.functional.interpolate(x, scale_factor=4, mode="nearest")
    y = small.corrupt(big, torch.Generator().manual_seed(0))
    assert y.shape == big.shape


def test_bad_config_and_frames_are_refused():
    with pytest.raises(ConfigError, match="sum to 1"):
        FamilyCorruptionConfig(p_clean=0.5)
    with pytest.raises(ConfigError, match="jpeg_quality"):
        FamilyCorruptionConfig(jpeg_quality=(0, 200))
    with pytest.raises(FrameError):
        FamilyCorruptor().corrupt(torch.zeros(2, 4, 8, 8), torch.Generator())


def test_protocols_make_their_corruptor_and_describe_it():
    x = _frames(8, b=6)
    for name in PROTOCOLS:
        corrupt, description = make_corruptor(
            name, seed=0, held_out=CorruptionConfig(num_fractals=4)
        )
        cur, prev = corrupt(x, x, torch.Generator().manual_seed(0))
        assert cur.shape == x.shape and description["protocol"] == name
        assert description["branches"] and isinstance(description["config"], dict)
    with pytest.raises(ConfigError, match="unknown training protocol"):
        make_corruptor("held_out")


TRAINING_MODULES = [
    ROOT / "flowdec" / "augment.py",
    ROOT / "flowdec" / "augment_family.py",
    ROOT / "flowdec" / "fractals.py",
    *sorted((ROOT / "flowdec" / "training").glob("*.py")),
]


@pytest.mark.parametrize("path", TRAINING_MODULES, ids=lambda p: p.name)
def test_training_code_never_imports_the_evaluation_corruptions(path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [node.module or ""] + [f"{node.module}.{a.name}" for a in node.names]
        for name in names:
            assert "evaluation.corruptions" not in name and "imagecorruptions" not in name, (
                f"{path.name} imports {name}"
            )


def test_training_never_loads_the_evaluation_corruptions_at_run_time():
    code = (
        "import sys, torch\n"
        "from flowdec.training import train_flow\n"
        "from flowdec.training.protocols import make_corruptor\n"
        "from flowdec.augment import CorruptionConfig\n"
        "x = torch.rand(4, 3, 16, 16)\n"
        "for p in ('held-out', 'family-aware'):\n"
        "    c, _ = make_corruptor(p, held_out=CorruptionConfig(num_fractals=2))\n"
        "    c(x, x, torch.Generator().manual_seed(0))\n"
        "bad = [m for m in sys.modules if m.startswith(('evaluation.corruptions', "
        "'imagecorruptions'))]\n"
        "assert not bad, bad\n"
        "print('ok')\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120
    )
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr[-2000:]


def test_canonicalisation_after_the_corruptor_stretches_squeezed_frames_only():
    from flowdec.training.protocols import with_canonicalisation

    corruptor, _ = make_corruptor("held-out", seed=0)
    assert with_canonicalisation(corruptor, "none") is corruptor
    yy, xx = torch.meshgrid(torch.linspace(0, 1, 32), torch.linspace(0, 1, 32), indexing="ij")
    scene = torch.stack([xx, yy, (xx + yy) / 2]).unsqueeze(0)  # spread ~0.9
    squeezed = 0.5 + 0.1 * (scene - 0.5)

    def squeeze_current(cur, prev, gen):  # a stand-in corruptor: contrast loss on the current
        return squeezed.expand_as(cur).clone(), prev

    wrapped = with_canonicalisation(squeeze_current, "contrast")
    cur, prev = wrapped(scene, scene, torch.Generator().manual_seed(0))
    assert torch.equal(prev, scene)  # a frame of normal range is not touched
    spread = lambda x: float(x.max() - x.min())  # noqa: E731
    assert spread(cur) > 4 * spread(squeezed) and 0.0 <= float(cur.min()) <= float(cur.max()) <= 1
    with pytest.raises(ConfigError, match="canonicalise"):
        with_canonicalisation(corruptor, "gamma")
