import numpy as np
import pytest

import flowdec.baselines  # noqa: F401 -- registers the baselines
from evaluation.corruptions import corrupt
from evaluation.metrics import psnr
from flowdec import AtomicAction, ConfigError, FrameError
from flowdec.baselines import (
    BilateralDecorruptor,
    MedianDecorruptor,
    NLMConfig,
    NLMDecorruptor,
)
from flowdec.decorruptor import DECORRUPTORS

NAMES = ("nlm", "bilateral", "median")


def _scene(h: int = 64, w: int = 64) -> np.ndarray:
    """Piecewise smooth test frame: coloured blocks with a gradient (denoisers like these)."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.zeros((h, w, 3), np.float32)
    img[..., 0] = np.where(xx < w / 2, 200, 60)
    img[..., 1] = np.where(yy < h / 2, 180, 40)
    img[..., 2] = 50 + 100 * xx / w
    return img.astype(np.uint8)


@pytest.mark.parametrize("name", NAMES)
def test_registered_contract(name):
    dec = DECORRUPTORS.get(name)()
    assert dec.name == name
    for shape in ((1, 1), (5, 3), (64, 48)):
        frame = np.random.default_rng(0).integers(0, 256, shape + (3,), dtype=np.uint8)
        before = frame.copy()
        out = dec.decorrupt(frame, AtomicAction.FORWARD_25)
        assert out.shape == frame.shape and out.dtype == np.uint8
        assert np.array_equal(out, dec.decorrupt(frame))  # deterministic, stateless
        assert np.array_equal(frame, before)
    with pytest.raises(FrameError):
        dec.decorrupt(np.zeros((8, 8), np.uint8))


@pytest.mark.parametrize("name", NAMES)
def test_reduces_gaussian_noise(name):
    clean = _scene()
    noisy = corrupt(clean, "gaussian_noise", 3, seed=0)
    out = DECORRUPTORS.get(name)().decorrupt(noisy)
    assert psnr(out, clean) > psnr(noisy, clean) + 5


def test_median_removes_impulse_noise():
    clean = _scene()
    noisy = corrupt(clean, "impulse_noise", 2, seed=0)
    out = MedianDecorruptor(kernel_size=3).decorrupt(noisy)
    assert psnr(out, clean) > psnr(noisy, clean) + 10


def test_nlm_treats_input_as_rgb():
    # OpenCV's colour NLM converts BGR to CIELAB: the RGB frame must be passed reversed
    import cv2

    noisy = corrupt(_scene(), "gaussian_noise", 2, seed=2)
    out = NLMDecorruptor(h=10, h_color=20).decorrupt(noisy)
    ref = cv2.fastNlMeansDenoisingColored(np.ascontiguousarray(noisy[..., ::-1]), None, 10, 20)
    assert np.array_equal(out, ref[..., ::-1])
    wrong = cv2.fastNlMeansDenoisingColored(noisy, None, 10, 20)
    assert not np.array_equal(out, wrong)
    # gentle settings leave a clean frame nearly unchanged
    clean = _scene()
    assert np.abs(NLMDecorruptor(h=3, h_color=3).decorrupt(clean).astype(int) - clean).mean() < 2


def test_stronger_nlm_smooths_more():
    noisy = corrupt(_scene(), "gaussian_noise", 3, seed=1)
    weak = NLMDecorruptor(h=3, h_color=3).decorrupt(noisy)
    strong = NLMDecorruptor(h=30, h_color=30).decorrupt(noisy)
    assert strong.astype(float).std(axis=(0, 1)).sum() < weak.astype(float).std(axis=(0, 1)).sum()


def test_configs():
    assert NLMDecorruptor().config == NLMConfig()
    assert NLMDecorruptor(NLMConfig(h=5.0), h_color=7.0).config == NLMConfig(h=5.0, h_color=7.0)
    assert BilateralDecorruptor(diameter=7).config.diameter == 7
    assert NLMConfig(h=3).to_dict()["h"] == 3
    for bad in (
        lambda: NLMDecorruptor(h=0),
        lambda: NLMDecorruptor(template_window=4),
        lambda: NLMDecorruptor(bogus=1),
        lambda: NLMDecorruptor(config="x"),
        lambda: BilateralDecorruptor(diameter=0),
        lambda: BilateralDecorruptor(sigma_color=-1),
        lambda: MedianDecorruptor(kernel_size=4),
        lambda: MedianDecorruptor(kernel_size=1),
    ):
        with pytest.raises(ConfigError):
            bad()
