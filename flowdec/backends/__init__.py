"""Inference backends: which runtime executes the velocity net, the codec and the DPM U-Net.

- ``"torch"`` (default): eager PyTorch (or the frozen TorchScript graphs of
  :mod:`flowdec.frozen` when ``frozen_graphs`` is on);
- ``"onnxruntime"``: the same weights exported to ONNX on first use per frame size, checked
  against eager and cached (:mod:`flowdec.backends.onnx_export`), run by ONNX Runtime on the CPU
  in float32 (:mod:`flowdec.backends.onnx_runtime`). Needs the ``onnx`` extra
  (``pip install 'flowdec-vln[onnx]'``); without it a :class:`BackendUnavailableError` says so.

Both keep every input check and the latent scaling in torch, so bad input raises the same typed
errors. ``flowdec export`` (:mod:`flowdec.backends.export_cli`) fills the cache ahead of time.
OpenVINO is not offered: on the 2-core machine it ran the U-Net 1.7x faster than eager but the
codec slower, so ONNX Runtime (2.0x / 1.1-1.2x) dominates it there.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import torch

from flowdec.backends.errors import (
    BackendConfigError,
    BackendError,
    BackendUnavailableError,
    ExportMismatchError,
)

#: the backend names FlowDecConfig.backend and DecDPM(backend=...) accept
BACKENDS: tuple[str, ...] = ("torch", "onnxruntime")

__all__ = [
    "BACKENDS",
    "BackendConfigError",
    "BackendError",
    "BackendUnavailableError",
    "ExportMismatchError",
    "check_backend",
    "glue_scope",
    "inference_calls",
]


def check_backend(name: object) -> str:
    """Return ``name`` if it is a known backend, else raise :class:`BackendConfigError`."""
    if name not in BACKENDS:
        raise BackendConfigError(f"unknown backend {name!r}; known: {list(BACKENDS)}")
    return str(name)


def glue_scope(backend: str, threads: int) -> contextlib.AbstractContextManager:
    """Where ``backend`` runs the networks outside torch, run torch itself on ``threads``
    threads for the work between their calls (0: torch's count unchanged); see
    :func:`flowdec.backends.onnx_runtime.glue_threads`. A no-op for ``"torch"``."""
    if check_backend(backend) == "torch" or threads == 0:
        return contextlib.nullcontext()
    from flowdec.backends.onnx_runtime import glue_threads

    return glue_threads(threads)


def inference_calls(
    backend: str,
    net,
    codec,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
    light_decoder=None,
    threads: int | None = None,
    cache_dir: str | Path | None = None,
) -> tuple[object, object]:
    """(velocity call, object with ``encode`` / ``decode``) that ``backend`` runs inference with.

    Args:
        backend: one of :data:`BACKENDS`.
        net: a :class:`~flowdec.velocity.VelocityNet` (``"onnxruntime"`` exports only that;
            the torch backend passes any callable through).
        codec: the :class:`~flowdec.codec.LatentCodec`.
        device, dtype: where inference runs; ``"onnxruntime"`` is CPU float32 only.
        light_decoder: decode with this :class:`~flowdec.light_decoder.LightDecoder`.
        threads: ONNX Runtime intra-op threads (default torch's thread count).
        cache_dir: the ONNX cache folder (default ``$FLOWDEC_ONNX_CACHE`` or
            ``~/.cache/flowdec/onnx``).
    """
    check_backend(backend)
    if backend == "torch":
        if light_decoder is not None:
            from flowdec.light_decoder import LightDecoderCodec

            return net, LightDecoderCodec(codec, light_decoder)
        return net, codec
    from flowdec.codec import LatentCodec
    from flowdec.velocity import VelocityNet

    if torch.device(device).type != "cpu" or dtype != torch.float32:
        raise BackendConfigError(
            f"backend 'onnxruntime' runs on the CPU in float32 only, asked for device "
            f"{str(device)!r} and dtype {dtype}; use backend='torch' there"
        )
    if not isinstance(net, VelocityNet):
        raise BackendConfigError(
            f"backend 'onnxruntime' exports a VelocityNet, got {type(net).__name__}; use "
            "backend='torch' for other velocity callables"
        )
    if not isinstance(codec, LatentCodec):
        raise BackendConfigError(
            f"backend 'onnxruntime' exports a LatentCodec, got {type(codec).__name__}"
        )
    from flowdec.backends.onnx_runtime import OrtCodec, OrtVelocity

    velocity = OrtVelocity(net, threads=threads, cache_dir=cache_dir)
    return velocity, OrtCodec(codec, light_decoder, threads=threads, cache_dir=cache_dir)
