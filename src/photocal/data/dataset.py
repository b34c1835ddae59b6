"""Streaming the dataset shards into training batches (torch ``IterableDataset``)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from ..bins import Bins
from ..camera import perspective_field, vfov_to_focal
from ..preprocess import Preprocess, letterbox, letterbox_box, to_tensor_layout
from .augment import colour_jitter, degrade, zoom_crop
from .build import decode_png, iter_shard, list_shards

__all__ = ["ShardStream", "encode_targets", "field_targets"]


def encode_targets(labels: list[dict], bins: dict[str, Bins], smoothing: float) -> dict:
    """Target distributions of the three heads for a list of labels (roll = horizon slope psi)."""
    values = {
        "psi": np.array([x["roll"] for x in labels]),
        "rho": np.array([x["rho_clipped"] for x in labels]),
        "vfov": np.array([x["vfov"] for x in labels]),
    }
    return {
        k: torch.from_numpy(bins[k].encode(v, smoothing).astype(np.float32))
        for k, v in values.items()
    }


def field_targets(
    label: dict, width: int, height: int, input_size: int, grid: int = 3
) -> np.ndarray:
    """The perspective field (latitude, up u, up v) at the centres of a ``grid x grid`` split
    of the letterboxed network input, for a ``width x height`` crop: ``(3, grid, grid)``.

    The cells are those of :meth:`~photocal.model.CalibrationNet.feature_map`; a centre that
    falls on the letterbox's grey still gets the field its ray would have.
    """
    x0, y0, nw, nh = letterbox_box(width, height, input_size)
    c = (np.arange(grid) + 0.5) * input_size / grid
    uu, vv = np.meshgrid((c - x0) * width / nw, (c - y0) * height / nh)
    focal = float(vfov_to_focal(label["vfov"], height))
    lat, up = perspective_field(
        np.stack([uu, vv], -1), label["pitch"], label["roll"], focal, width, height
    )
    return np.concatenate([lat[None], up.transpose(2, 0, 1)]).astype(np.float32)


class ShardStream(IterableDataset):
    """Samples from a split's shards: ``(image (3, S, S), label dict)``.

    ``augment`` turns on colour jitter, camera-like degradations and horizontal flips (which
    negate the roll); ``zoom`` > 0 is the share of training crops replaced by their centre
    0.6-1.0 (:func:`~photocal.data.augment.zoom_crop`, labels adjusted); ``field`` adds each
    sample's :func:`field_targets` to its label as ``"field"``. With ``shuffle`` the
    shard order changes every epoch and samples pass a shuffle buffer. ``skip`` drops the first
    samples of the epoch, counted over all ranks (to resume mid-epoch).

    Under distributed training ``rank`` of ``world`` processes keeps the samples whose place in
    their shard is ``rank`` modulo ``world`` (every rank reads each of its workers' shards, but
    decodes only its own samples), so an epoch passes each crop once over all ranks and
    workers whatever the number of shards.
    """

    def __init__(
        self,
        folder: str | Path,
        split: str,
        preprocess: Preprocess,
        augment: bool,
        shuffle: bool,
        seed: int = 0,
        buffer: int = 2000,
        zoom: float = 0.0,
        field: bool = False,
    ):
        self.shards = list_shards(folder, split)
        if not self.shards:
            raise ValueError(f"{folder}: no '{split}' shards (build the dataset first)")
        self.pre, self.augment, self.shuffle, self.zoom = preprocess, augment, shuffle, zoom
        self.field = field
        if zoom > 0:  # the ranges the dataset was built to (its labels' limits)
            build = json.loads((Path(folder) / "config.json").read_text())["build"]
            self.rho_limit, self.vfov_min = build["rho_limit"], build["vfov_range"][0]
        self.seed, self.buffer, self.epoch, self.skip = seed, buffer, 0, 0
        self.rank, self.world = 0, 1

    def _prepare(self, png: bytes, label: dict, rng: np.random.Generator):
        image = decode_png(png)
        label = dict(label)
        if self.augment:
            if self.zoom > 0 and rng.random() < self.zoom:
                image, label = zoom_crop(
                    image, label, float(rng.uniform(0.6, 1.0)), self.rho_limit, self.vfov_min
                )
            image = colour_jitter(image, rng)
            image = degrade(image, rng)
            if rng.random() < 0.5:
                image = image[:, ::-1]
                label["roll"] = -label["roll"]
            interp = (cv2.INTER_LINEAR, cv2.INTER_CUBIC, cv2.INTER_AREA)[int(rng.integers(3))]
        else:
            interp = cv2.INTER_LINEAR
        x = letterbox(np.ascontiguousarray(image), self.pre.input_size, interp)
        if self.field:
            label["field"] = field_targets(
                label, image.shape[1], image.shape[0], self.pre.input_size
            )
        return torch.from_numpy(to_tensor_layout(x, self.pre.mean, self.pre.std)), label

    def __iter__(self):
        info = get_worker_info()
        wid, nw = (info.id, info.num_workers) if info else (0, 1)
        # One shard order for every worker (each takes its share of it), a shuffle of its own.
        order_rng = np.random.default_rng([self.seed, self.epoch])
        n = len(self.shards)
        order = order_rng.permutation(n) if self.shuffle else np.arange(n)
        mine = [self.shards[i] for i in order[wid::nw]]
        stream = [self.seed, self.epoch, self.rank * nw + wid]
        # The buffer's draws and each sample's augmentation have generators of their own, so a
        # resumed epoch replays the buffer over the samples it skips without decoding them and
        # goes on exactly as the uninterrupted epoch would have.
        pick = np.random.default_rng(stream + [0])
        skip = int(math.ceil(self.skip / (nw * self.world)))

        def raw():
            for shard in mine:
                for i, sample in enumerate(iter_shard(shard, decode=False)):
                    if i % self.world == self.rank:
                        yield sample

        def ordered():
            if not self.shuffle:
                yield from raw()
                return
            buf = []
            for sample in raw():
                buf.append(sample)
                if len(buf) >= self.buffer:
                    j = int(pick.integers(len(buf)))
                    buf[j], buf[-1] = buf[-1], buf[j]
                    yield buf.pop()
            pick.shuffle(buf)
            yield from buf

        for k, (png, label) in enumerate(ordered()):
            if k >= skip:
                yield self._prepare(png, label, np.random.default_rng(stream + [1, k]))


def collate(batch):
    images = torch.stack([b[0] for b in batch])
    return images, [b[1] for b in batch]
