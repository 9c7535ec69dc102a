"""Frozen TorchScript graphs of the inference networks: the same calls, faster on the CPU.

``torch.jit.trace`` + ``torch.jit.freeze`` + ``torch.jit.optimize_for_inference`` fold the weights
into the graph as constants and let oneDNN fuse the convolutions with their neighbours, which
can save time on the CPU; outputs agree with eager PyTorch to ~1e-5. It is opt-in
(``FlowDecConfig.frozen_graphs``, ``DecDPM(frozen_graphs=True)``): on the 2-core machine,
``benchmarks/latency.py`` (which times frozen against eager side by side, four runs) gave
0.83-1.1x the eager time per U-Net evaluation but a slower codec (1.1-2x), so a whole 5-step
frame took 0.85-1.0x: no reliable gain there. Measure on your machine first.

A trace fixes every shape-dependent branch of the traced code, so :class:`FrozenGraphs` traces one
graph per input signature (shapes, dtypes, device) on first use and keeps the most recent
``max_graphs``: the first frame of a new size or batch costs a trace (about a second per network
on 2 cores). The graphs hold the weights as they were when traced: these wrappers are for
inference only. Build new ones after the weights change (training never uses them).

- :class:`FrozenVelocity`: a :class:`~flowdec.velocity.VelocityNet` call
  ``(z_t, t, z_cur, diff, action_ids) -> velocity``, inputs checked as the eager net checks them;
- :class:`FrozenCodec`: a :class:`~flowdec.codec.LatentCodec`'s ``encode`` / ``decode``.
"""

from __future__ import annotations

import warnings
from collections import OrderedDict

import torch
from torch import nn

from flowdec.codec import DecoderPath, EncoderPath, LatentCodec
from flowdec.velocity import VelocityNet

Signature = tuple[tuple[tuple[int, ...], torch.dtype, torch.device], ...]


def freezable(device: torch.device | str, dtype: torch.dtype) -> bool:
    """Whether frozen graphs are used for this device and dtype (CPU float32 only).

    On CUDA and in half precision the eager kernels are already the fast path.
    """
    return torch.device(device).type == "cpu" and dtype == torch.float32


class FrozenGraphs:
    """Call ``module(*inputs)`` through a frozen trace per input signature (LRU cache).

    Args:
        module: an ``nn.Module`` whose forward takes and returns tensors; put in eval mode.
        max_graphs: how many traced signatures to keep (each holds a copy of the weights).
    """

    def __init__(self, module: nn.Module, max_graphs: int = 8) -> None:
        if max_graphs < 1:
            raise ValueError(f"max_graphs must be >= 1, got {max_graphs}")
        self.module = module.eval()
        self.max_graphs = max_graphs
        self._graphs: OrderedDict[Signature, torch.jit.ScriptModule] = OrderedDict()

    def __len__(self) -> int:
        return len(self._graphs)

    @torch.no_grad()
    def _trace(self, inputs: tuple[torch.Tensor, ...]) -> torch.jit.ScriptModule:
        with warnings.catch_warnings():
            # shape-dependent branches become constants: intended, one graph per signature
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            # TorchScript is in maintenance in torch 2.x; torch.compile would cost a C++ build
            # per shape at start-up on these CPUs, so the deprecated trace stays the fast path
            warnings.simplefilter("ignore", DeprecationWarning)
            traced = torch.jit.trace(self.module, inputs, check_trace=False)
            return torch.jit.optimize_for_inference(torch.jit.freeze(traced.eval()))

    @torch.no_grad()
    def __call__(self, *inputs: torch.Tensor) -> torch.Tensor:
        key = tuple((tuple(x.shape), x.dtype, x.device) for x in inputs)
        graph = self._graphs.get(key)
        if graph is None:
            graph = self._trace(inputs)
            self._graphs[key] = graph
            if len(self._graphs) > self.max_graphs:
                self._graphs.popitem(last=False)
        else:
            self._graphs.move_to_end(key)
        return graph(*inputs)


class _UNetSample(nn.Module):
    """``unet(x, t_scaled, class_labels=ids).sample`` as a tensors-in, tensor-out module."""

    def __init__(self, unet: nn.Module) -> None:
        super().__init__()
        self.unet = unet

    def forward(self, x: torch.Tensor, t_scaled: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        return self.unet(x, t_scaled, class_labels=ids).sample


class FrozenVelocity:
    """A :class:`VelocityNet`'s call, with its U-Net run as frozen graphs (see module doc)."""

    def __init__(self, net: VelocityNet, max_graphs: int = 8) -> None:
        self.net = net
        self.config = net.config  # what FlowDec reads for shape checks
        self.graphs = FrozenGraphs(_UNetSample(net.unet), max_graphs)

    def __call__(
        self,
        z_t: torch.Tensor,
        t: torch.Tensor | float,
        z_cur: torch.Tensor,
        diff: torch.Tensor | None,
        action_ids: torch.Tensor,
    ) -> torch.Tensor:
        """Velocity (B, C, h, w), as :meth:`VelocityNet.forward`."""
        x, t_scaled, ids, t = self.net.prepare(z_t, t, z_cur, diff, action_ids)
        return self.net.velocity_from_output(self.graphs(x, t_scaled, ids), z_t, z_cur, t)


class FrozenCodec:
    """A :class:`LatentCodec`'s ``encode`` / ``decode`` run as frozen graphs (see module doc)."""

    def __init__(self, codec: LatentCodec, max_graphs: int = 8) -> None:
        self.codec = codec
        self.encoder = FrozenGraphs(EncoderPath(codec.vae), max_graphs)
        self.decoder = FrozenGraphs(DecoderPath(codec.vae), max_graphs)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Images (B, 3, H, W) in [-1, 1] -> scaled latents (B, C, H/f, W/f)."""
        self.codec.check_images(x)
        x = x.to(device=self.codec.device, dtype=self.codec.dtype)
        mean, _ = torch.chunk(self.encoder(x), 2, dim=1)
        return self.codec.scale(mean)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Scaled latents (B, C, h, w) -> images (B, 3, f*h, f*w) in [-1, 1]."""
        return self.decoder(self.codec.unscale(z)).clamp(-1.0, 1.0)
