"""Running the network: PyTorch, or ONNX Runtime without torch.

A network here is a callable from a float32 batch ``(B, 3, S, S)`` (the preprocessed photos) to
``{head: (B, n) logits}`` as NumPy arrays. ``TorchNet`` wraps a ``CalibrationNet``; ``OnnxNet``
an ONNX file made by :func:`export_onnx` (``photocal model export-onnx``), which carries the
checkpoint's bins, preprocessing and metadata (sigma calibration included) in its metadata, so an
ONNX file alone is a complete model. Its weights are the checkpoint's, stored in half precision
as they are and with batch norm unfolded (ONNX Runtime folds it when it loads the file; storing
folded weights in half precision would round them: up to 0.09 deg of pitch), so it computes
what the checkpoint does to about 1e-5 deg. :func:`quantize_onnx` makes an int8 model of an
export (the shipped ``default.onnx`` is one): on a CPU, about half the float export's time with
mirror averaging.
"""

from __future__ import annotations

import contextlib
import json
import logging
import tempfile
import warnings
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from .atomic import atomic_path
from .bins import Bins
from .preprocess import Preprocess

__all__ = [
    "HEADS",
    "TorchNet",
    "OnnxNet",
    "load_onnx",
    "export_onnx",
    "quantize_onnx",
    "read_checkpoint_info",
    "OPSET",
]

HEADS = ("psi", "rho", "vfov")
OPSET = 18
# Each network's first convolutions (by depth from the input) and its heads stay float in an
# int8 export: quantizing them moves the answers most (docs/EXPERIMENTS.md, "Static int8
# quantization of the ONNX export")
INT8_FLOAT_CONVS = 3


class TorchNet:
    """A ``CalibrationNet`` as a NumPy-in, NumPy-out callable (no gradients)."""

    def __init__(self, model, device="cpu"):
        import torch

        self.model, self.device = model, torch.device(device)

    def _forward(self, batch: np.ndarray, softmax: bool) -> dict[str, np.ndarray]:
        import torch

        with torch.no_grad():
            out = self.model(torch.from_numpy(batch).to(self.device))
            return {
                k: (torch.softmax(out[k].float(), -1) if softmax else out[k].float()).cpu().numpy()
                for k in HEADS
            }

    def __call__(self, batch: np.ndarray) -> dict[str, np.ndarray]:
        return self._forward(batch, softmax=False)

    def probabilities(self, batch: np.ndarray) -> dict[str, np.ndarray]:
        """Softmax distributions ``{head: (B, n)}`` (computed by torch, in float32)."""
        return self._forward(batch, softmax=True)


class OnnxNet:
    """An ONNX Runtime session of an exported network."""

    def __init__(self, path: str | Path, threads: int = 0):
        import onnxruntime as ort

        so = ort.SessionOptions()
        if threads:
            so.intra_op_num_threads = threads
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])

    def __call__(self, batch: np.ndarray) -> dict[str, np.ndarray]:
        out = self.session.run(list(HEADS), {"image": np.ascontiguousarray(batch, np.float32)})
        return dict(zip(HEADS, out))

    def probabilities(self, batch: np.ndarray) -> dict[str, np.ndarray]:
        """Softmax distributions ``{head: (B, n)}`` (float32)."""
        out = {}
        for k, z in self(batch).items():
            e = np.exp(z - z.max(-1, keepdims=True))
            out[k] = e / e.sum(-1, keepdims=True)
        return out


def read_checkpoint_info(path: str | Path) -> dict:
    """A checkpoint's ``info`` metadata (training config, validation metrics, ...), no weights;
    of a ``.safetensors`` checkpoint or an ``.onnx`` export."""
    from safetensors import safe_open

    if Path(path).suffix == ".onnx":
        return load_onnx(path, threads=1)[3]
    try:
        with safe_open(str(path), framework="np") as f:
            return json.loads((f.metadata() or {}).get("info", "{}"))
    except Exception as exc:
        raise ValueError(f"{path}: not a photocal checkpoint ({exc})") from None


def load_onnx(path: str | Path, threads: int = 0):
    """An exported model -> ``(OnnxNet, bins, preprocess, info)``, as ``load_checkpoint``
    (ONNX Runtime alone: no torch, no onnx package)."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no such model")
    try:
        net = OnnxNet(path, threads)
    except Exception as exc:  # onnxruntime raises its own load errors
        raise ValueError(f"{path}: not an ONNX model ({str(exc).splitlines()[0]})") from None
    return (net, *_photocal_metadata(net.session.get_modelmeta().custom_metadata_map, path))


def _photocal_metadata(meta: dict, path) -> tuple[dict, Preprocess, dict]:
    """``(bins, preprocess, info)`` from an export's metadata ``{key: value}``."""
    if "photocal_bins" not in meta:
        raise ValueError(f"{path}: not a photocal ONNX model (no bins in its metadata)")
    bins = {k: Bins(np.asarray(v, float)) for k, v in json.loads(meta["photocal_bins"]).items()}
    pre = Preprocess(**json.loads(meta["photocal_preprocess"]))
    return bins, pre, json.loads(meta.get("photocal_info", "{}"))


def _store_half(proto) -> None:
    """Store each float32 weight that half precision holds exactly as float16, cast back to
    float32 when the graph is loaded (the arithmetic stays float32): half the file, the same
    numbers."""
    from onnx import TensorProto, helper, numpy_helper

    casts = []
    for t in proto.graph.initializer:
        a = numpy_helper.to_array(t)
        if a.dtype != np.float32 or not np.array_equal(a.astype(np.float16), a):
            continue
        name = t.name
        t.CopyFrom(numpy_helper.from_array(a.astype(np.float16), name + "_f16"))
        casts.append(helper.make_node("Cast", [name + "_f16"], [name], to=TensorProto.FLOAT))
    nodes = casts + list(proto.graph.node)
    del proto.graph.node[:]
    proto.graph.node.extend(nodes)


@contextlib.contextmanager
def _quiet_loggers(*names):
    """The named loggers silenced below errors for the block."""
    loggers = [logging.getLogger(n) for n in names]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


def export_onnx(checkpoint: str | Path, out: str | Path) -> Path:
    """Export a safetensors checkpoint to one self-contained ONNX file (dynamic batch, opset
    ``OPSET``; bins, preprocessing and metadata in its metadata)."""
    from .extras import require

    require("export", "exporting to ONNX")
    import onnx
    import onnxscript.optimizer
    import torch

    from .model import load_checkpoint

    model, bins, pre, info = load_checkpoint(checkpoint)

    class Heads(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, image):
            o = self.m(image)
            return o["psi"], o["rho"], o["vfov"]

    out = Path(out)
    batch = torch.export.Dim("batch", min=1, max=4096)
    example = torch.zeros(2, 3, pre.input_size, pre.input_size)
    # Batch norm unfolded, so that the checkpoint's half-precision weights stay exact in half
    # precision: exported unoptimised, stored half, then optimised (a weight behind a Cast is
    # not folded into its convolution; ONNX Runtime folds both when it loads the file).
    with (
        tempfile.TemporaryDirectory() as tmp,  # the exporter's file and its weights' side file
        warnings.catch_warnings(),
        _quiet_loggers("torch.onnx", "torch._dynamo", "torch.export"),
    ):
        # the exporter's own chatter (deprecations, torchvision's absent ops): not the user's
        warnings.simplefilter("ignore")
        exported = Path(tmp) / "exported.onnx"
        torch.onnx.export(Heads(model.eval()).eval(), (example,), str(exported),
                          input_names=["image"], output_names=list(HEADS),
                          dynamic_shapes={"image": {0: batch}}, opset_version=OPSET, dynamo=True,
                          verbose=False, optimize=False)  # fmt: skip
        proto = onnx.load(str(exported))  # weights and all, from the side file
    _store_half(proto)
    proto = onnxscript.optimizer.optimize(proto)
    meta = {
        "photocal_bins": json.dumps({k: np.asarray(b.edges).tolist() for k, b in bins.items()}),
        "photocal_preprocess": json.dumps(pre.as_dict()),
        "photocal_info": json.dumps(info),
        "photocal_source": Path(checkpoint).name,
    }
    onnx.checker.check_model(proto)
    return _save_onnx(proto, meta, out)


def _save_onnx(proto, meta: dict, out: str | Path) -> Path:
    """Write ``proto`` to ``out`` (atomically) with ``meta`` as its whole metadata."""
    import onnx

    del proto.metadata_props[:]
    for k, v in meta.items():
        proto.metadata_props.add(key=k, value=v)
    with atomic_path(out) as partial:
        onnx.save(proto, str(partial))
    return Path(out)


def update_onnx_info(src: str | Path, dst: str | Path, updates: dict) -> Path:
    """Copy an ONNX export to ``dst`` with ``updates`` merged into its photocal ``info``
    metadata; the graph and its weights (float or int8) are kept byte for byte."""
    import onnx

    proto = onnx.load(str(src))
    meta = {p.key: p.value for p in proto.metadata_props}
    _photocal_metadata(meta, src)  # not a photocal export: a one-line error
    meta["photocal_info"] = json.dumps({**json.loads(meta.get("photocal_info", "{}")), **updates})
    return _save_onnx(proto, meta, dst)


def _float_nodes(graph, float_convs: int) -> list[str]:
    """Names of the nodes an int8 export keeps float: the heads (``Gemm``) and each
    convolution within the first ``float_convs`` of any path from the input."""
    depth, keep = {}, []
    for node in graph.node:  # ONNX graphs are stored in topological order
        d = max((depth.get(i, 0) for i in node.input), default=0) + (node.op_type == "Conv")
        for o in node.output:
            depth[o] = d
        if node.op_type == "Gemm" or (node.op_type == "Conv" and d <= float_convs):
            keep.append(node.name)
    return keep


def quantize_onnx(
    model: str | Path,
    photos: Iterable[np.ndarray],
    out: str | Path,
    float_convs: int = INT8_FLOAT_CONVS,
) -> Path:
    """Static int8 quantization of an exported model (QDQ: weights int8 per output channel in
    7 bits, activations uint8 with ranges calibrated on ``photos`` — uint8 RGB, each also
    mirrored, as the calibrator preprocesses them); the heads and each network's first
    ``float_convs`` convolutions stay float. Seven-bit weights keep ONNX Runtime's uint8 x int8
    products from saturating on x86 CPUs without VNNI (AVX2, AVX-512F), whose 16-bit pairwise
    sums would otherwise clamp, so every CPU computes the same answers. One self-contained
    ``.onnx`` with the model's metadata and a ``photocal_quantization`` record; it runs where
    the float export does."""
    from .extras import require

    require("export", "quantizing an ONNX model")
    out = Path(out)
    if out.resolve() == Path(model).resolve():
        raise ValueError(f"{out}: the output would overwrite the model it quantizes")
    import onnx
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    source = onnx.load(str(model))
    meta = {p.key: p.value for p in source.metadata_props}
    _, preprocess, _ = _photocal_metadata(meta, model)
    batches = []
    for image in photos:
        x = preprocess(image)
        batches.append(np.stack([x, x[..., ::-1]]).astype(np.float32))
    if not batches:
        raise ValueError("no photos to calibrate the int8 quantization on")

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.left = iter(batches)

        def get_next(self):
            batch = next(self.left, None)
            return None if batch is None else {"image": batch}

    with tempfile.TemporaryDirectory() as tmp:
        prepared, quantized = Path(tmp) / "prepared.onnx", Path(tmp) / "int8.onnx"
        # shapes inferred and the graph optimised first (the half-precision weights' casts
        # folded), as ONNX Runtime's quantizer expects
        with warnings.catch_warnings(), _quiet_loggers("root"):
            warnings.simplefilter("ignore")
            quant_pre_process(str(model), str(prepared))
            graph = onnx.load(str(prepared), load_external_data=False).graph
            keep = _float_nodes(graph, float_convs)
            quantize_static(str(prepared), str(quantized), Reader(), quant_format=QuantFormat.QDQ,
                            per_channel=True, reduce_range=True, weight_type=QuantType.QInt8,
                            activation_type=QuantType.QUInt8,
                            calibrate_method=CalibrationMethod.MinMax,
                            nodes_to_exclude=keep)  # fmt: skip
        proto = onnx.load(str(quantized))
    meta["photocal_quantization"] = json.dumps(
        {"scheme": "int8 QDQ, weights per channel in 7 bits, activations uint8 (min-max)",
         "float": f"heads and each network's first {float_convs} convolutions",
         "calibration_photos": len(batches)}
    )  # fmt: skip
    return _save_onnx(proto, meta, out)
