"""ONNX Runtime versions of the inference calls: the same signatures as the eager networks.

- :class:`OrtGraph`: one network, exported and checked per input shape on first use
  (:func:`flowdec.backends.onnx_export.export_graph`, cached on disk), run in an
  ``onnxruntime.InferenceSession``;
- :class:`OrtVelocity`: a :class:`~flowdec.velocity.VelocityNet`'s call ``(z_t, t, z_cur, diff,
  action_ids) -> velocity``, its inputs checked and built by the net's own ``prepare`` and its
  output read by ``velocity_from_output``; only the U-Net runs in ONNX Runtime;
- :class:`OrtCodec`: a :class:`~flowdec.codec.LatentCodec`'s ``encode`` / ``decode`` (or a
  :class:`~flowdec.light_decoder.LightDecoder` as the decoder).

Sessions run fp32 on the CPU with ``threads`` intra-op threads (default: torch's thread count
when the session opens, outside any :func:`glue_threads` scope), one inter-op thread and
``session.intra_op.allow_spinning = "0"``: with spinning on, ONNX Runtime's idle threads compete
with torch's between calls and whole frames took twice the time of their parts on 2 cores.
Graphs hold the weights as they were when exported: build new wrappers after the weights change.

The other direction matters too: after each parallel torch op, torch's OpenMP workers spin for a
while, and on 2 cores they take the core ONNX Runtime's next call needs. :func:`glue_threads`
runs the torch work between the calls (input checks, latent scaling, the Euler update, eq. 12)
on one thread; FlowDec and Dec-DPM wrap each frame batch in it
(``benchmarks/latency.py``, ``docs/benchmark/issue21/``).
"""

from __future__ import annotations

import contextlib
import contextvars
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import torch
from torch import nn

from flowdec.backends.errors import BackendUnavailableError
from flowdec.backends.onnx_export import (
    ExportRecord,
    InputSpec,
    Tolerance,
    export_graph,
    weights_sha256,
)
from flowdec.codec import DecoderPath, EncoderPath, LatentCodec

#: per input tensor (batch axis dropped) -> its InputSpec
SpecFactory = Callable[[Sequence[torch.Tensor]], Sequence[InputSpec]]


def require_onnxruntime():
    """The ``onnxruntime`` module, or :class:`BackendUnavailableError` saying what to install."""
    try:
        import onnxruntime
    except ImportError as err:
        raise BackendUnavailableError(
            "backend 'onnxruntime' needs the optional package onnxruntime (and onnx + onnxscript "
            "to export): pip install 'flowdec-vln[onnx]'"
        ) from err
    return onnxruntime


#: torch's thread count outside the innermost :func:`glue_threads` scope (None: no scope)
_OUTER_THREADS: contextvars.ContextVar[int | None] = contextvars.ContextVar(
    "flowdec_outer_torch_threads", default=None
)


@contextlib.contextmanager
def glue_threads(threads: int) -> Iterator[None]:
    """Run torch on ``threads`` threads inside (0: leave torch's count as it is).

    Sessions opened inside still take the count from outside the scope, so a first frame
    restored inside it does not leave ONNX Runtime on one thread. ``torch.set_num_threads`` is
    process-wide: inside, torch work of other Python threads runs on ``threads`` too.
    """
    if threads < 0:
        raise ValueError(f"glue threads must be >= 0, got {threads}")
    outer = torch.get_num_threads()
    if threads == 0 or threads == outer:
        yield
        return
    token = _OUTER_THREADS.set(_OUTER_THREADS.get() or outer)
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(outer)
        _OUTER_THREADS.reset(token)


def open_session(path: str | Path, threads: int | None = None):
    """An ``InferenceSession`` on the CPU with the options the module doc gives."""
    ort = require_onnxruntime()
    options = ort.SessionOptions()
    options.intra_op_num_threads = int(threads or _OUTER_THREADS.get() or torch.get_num_threads())
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


class OrtGraph:
    """Run ``module(*inputs)`` through ONNX Runtime, one checked export per input shape.

    Args:
        graph: the graph's name in the cache ("unet", "encoder", ...).
        module: the eval-mode module to export (tensors in, one tensor out).
        specs: builds the :class:`InputSpec` of each input from the first call's tensors.
        threads: intra-op threads of the sessions (default: torch's at session opening).
        cache_dir: the export cache (default :func:`~flowdec.backends.onnx_export.cache_dir`).
        tolerance: the export check's tolerance.
        max_sessions: how many shapes keep an open session (least recently used dropped).
        exporter: see :data:`~flowdec.backends.onnx_export.EXPORTERS`.
    """

    def __init__(
        self,
        graph: str,
        module: nn.Module,
        specs: SpecFactory,
        threads: int | None = None,
        cache_dir: str | Path | None = None,
        tolerance: Tolerance | None = None,
        max_sessions: int = 8,
        exporter: str = "torchscript",
    ) -> None:
        require_onnxruntime()
        self.graph = graph
        self.module = module.eval()
        self.specs = specs
        self.threads = threads
        self.cache_dir = cache_dir
        self.tolerance = tolerance
        self.max_sessions = max_sessions
        self.exporter = exporter
        self.records: dict[tuple, ExportRecord] = {}
        self._sessions: OrderedDict[tuple, tuple[object, list[str]]] = OrderedDict()
        self._weights_hash: str | None = None

    def __len__(self) -> int:
        return len(self._sessions)

    def prepare(self, *inputs: torch.Tensor) -> ExportRecord:
        """Export (or find in the cache) and open the graph for inputs shaped like these."""
        key = tuple((tuple(x.shape[1:]), x.dtype) for x in inputs)
        if key not in self._sessions:
            if self._weights_hash is None:
                self._weights_hash = weights_sha256(self.module)
            specs = list(self.specs(inputs))
            record = export_graph(
                self.graph,
                self.module,
                specs,
                self.cache_dir,
                self.tolerance,
                weights_hash=self._weights_hash,
                exporter=self.exporter,
            )
            self.records[key] = record
            self._sessions[key] = (open_session(record.path, self.threads), [s.name for s in specs])
            if len(self._sessions) > self.max_sessions:
                self._sessions.popitem(last=False)
        else:
            self._sessions.move_to_end(key)
        return self.records[key]

    def __call__(self, *inputs: torch.Tensor) -> torch.Tensor:
        self.prepare(*inputs)
        session, names = self._sessions[tuple((tuple(x.shape[1:]), x.dtype) for x in inputs)]
        feed = {
            n: x.detach().cpu().contiguous().numpy() for n, x in zip(names, inputs, strict=True)
        }
        return torch.from_numpy(session.run(None, feed)[0])


class _UNetOutput(nn.Module):
    """``unet(x, t_scaled, class_labels=ids).sample``: tensors in, tensor out."""

    def __init__(self, unet: nn.Module) -> None:
        super().__init__()
        self.unet = unet

    def forward(self, x: torch.Tensor, t_scaled: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        return self.unet(x, t_scaled, class_labels=ids).sample


def _image_specs(name: str) -> SpecFactory:
    return lambda xs: [InputSpec(name, tuple(xs[0].shape[1:]), kind="uniform", low=-1, high=1)]


def _latent_specs(name: str) -> SpecFactory:
    return lambda xs: [InputSpec(name, tuple(xs[0].shape[1:]), kind="normal")]


class OrtVelocity:
    """A :class:`~flowdec.velocity.VelocityNet`'s call with its U-Net in ONNX Runtime."""

    def __init__(
        self,
        net,
        threads: int | None = None,
        cache_dir: str | Path | None = None,
        exporter: str = "torchscript",
    ) -> None:
        self.net = net.eval()
        self.config = net.config  # what FlowDec reads for its shape checks
        cfg = net.config

        def specs(xs: Sequence[torch.Tensor]) -> list[InputSpec]:
            return [
                InputSpec("x", tuple(xs[0].shape[1:]), kind="normal"),
                InputSpec("t_scaled", (), kind="uniform", low=0.0, high=cfg.time_scale),
                InputSpec("ids", (), dtype="int64", kind="int", low=0, high=cfg.num_action_ids),
            ]

        self.graph = OrtGraph(
            "unet", _UNetOutput(net.unet), specs, threads, cache_dir, exporter=exporter
        )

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
        out = self.graph(x.float(), t_scaled.float(), ids.long())
        return self.net.velocity_from_output(out, z_t, z_cur, t)


class OrtCodec:
    """A :class:`LatentCodec`'s ``encode`` / ``decode`` with both networks in ONNX Runtime.

    Args:
        codec: the codec (its checks and latent scaling stay in torch).
        light_decoder: decode with this :class:`~flowdec.light_decoder.LightDecoder` instead
            of the codec's decoder.
        threads, cache_dir, exporter: as :class:`OrtGraph`.
    """

    def __init__(
        self,
        codec: LatentCodec,
        light_decoder: nn.Module | None = None,
        threads: int | None = None,
        cache_dir: str | Path | None = None,
        exporter: str = "torchscript",
    ) -> None:
        self.codec = codec
        self.encoder = OrtGraph(
            "encoder", EncoderPath(codec.vae), _image_specs("x"), threads, cache_dir,
            exporter=exporter,
        )  # fmt: skip
        self.light = light_decoder is not None
        if light_decoder is not None:
            from flowdec.light_decoder import check_compatible

            check_compatible(codec, light_decoder)
        if light_decoder is None:
            decoder, name = DecoderPath(codec.vae), "decoder"
        else:
            decoder, name = light_decoder.eval(), "light-decoder"
        self.decoder = OrtGraph(
            name, decoder, _latent_specs("z"), threads, cache_dir, exporter=exporter
        )

    @property
    def latent_channels(self) -> int:
        return self.codec.latent_channels

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Images (B, 3, H, W) in [-1, 1] -> scaled latents (B, C, H/f, W/f)."""
        self.codec.check_images(x)
        mean, _ = torch.chunk(self.encoder(x.float()), 2, dim=1)
        return self.codec.scale(mean)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Scaled latents (B, C, h, w) -> images (B, 3, f*h, f*w) in [-1, 1]."""
        z_in = self.codec.unscale(z)  # checks the shape
        if self.light:  # the light decoder reads scaled latents
            z_in = z.float()
        return self.decoder(z_in.float()).clamp(-1.0, 1.0)
