"""The training-dataset builder: perspective crops with labels, in shards split by scene.

Layout of a built dataset::

    OUT/config.json            the resolved build config (with the panorama manifest)
    OUT/splits.json            scene -> split
    OUT/{split}-{k:05d}.tar    shards: NNNNNNN.png (uint8 crop) + NNNNNNN.json (its label)
    OUT/summary.json           counts, speed, size, and the accepted distribution vs Table 1

Every crop is drawn from Table 1 (``sampling.py``) and then accepted only if the source can
resolve it at the largest effective resolution (so sharpness stays independent of the camera),
its vfov lies in the network's bin range and its roll within +-90 deg. It is rendered at an
effective height drawn log-uniformly from ``effective_heights`` independently of the camera,
tone-mapped with random exposure when the source is HDR, and stored at that resolution; the
shared preprocessing letterboxes it to the network's input at load time.

Shards are written whole (to a temporary name, then renamed) and each is seeded from
``(seed, split, shard index)``: a rerun skips finished shards and gives identical bytes.
"""

from __future__ import annotations

import io
import json
import math
import sys
import tarfile
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from ..atomic import atomic_path
from ..camera import Camera, pitch_to_rho, vfov_to_focal
from ..panorama import Panorama, crop_from_panorama, load_panorama
from ..registry import sha256_file
from .augment import tonemap
from .sampling import SamplerConfig, iter_cameras, sample_cameras
from .sources import read_manifest

__all__ = [
    "BuildConfig",
    "build_dataset",
    "assign_splits",
    "export_labelled_folder",
    "iter_shard",
    "decode_png",
    "list_shards",
    "sample_crops",
]

SPLITS = ("train", "val", "test")


@dataclass
class BuildConfig:
    seed: int = 0
    crops_per_panorama: dict = field(default_factory=lambda: {"train": 7, "val": 100, "test": 100})
    val_scenes: int = 4
    test_scenes: int = 4
    shard_size: int = 1000
    effective_heights: tuple[int, int] = (24, 56)
    vfov_range: tuple[float, float] = (0.2, 1.8)  # radians, the vFoV bins' range
    max_abs_roll: float = math.pi / 2
    rho_limit: float = 1.6  # labels beyond are clipped and marked saturated
    # Training crops per panorama of the extra (e.g. rendered) folders; 0 = as for real ones.
    # A list gives one count per extra folder, in order (the last one for any further folder).
    extra_crops_per_panorama: int | list[int] = 0
    sampler: SamplerConfig = field(default_factory=SamplerConfig)

    def __post_init__(self):
        for split, n in self.crops_per_panorama.items():
            if n < 1:
                raise ValueError(f"{split} crops per panorama must be 1 or more, got {n}")
        if self.shard_size < 1:
            raise ValueError(f"the shard size must be 1 or more crops, got {self.shard_size}")
        lo, hi = self.effective_heights
        if not 0 < lo <= hi:
            raise ValueError(
                f"effective heights MIN MAX must satisfy 0 < MIN <= MAX, got {lo} {hi}"
            )
        share = self.sampler.extreme_pitch_prob
        if not 0 <= share <= 1:
            raise ValueError(f"the share of extreme pitches must be within 0-1, got {share:g}")
        extra = self.extra_crops_per_panorama
        if any(k < 0 for k in (extra if isinstance(extra, list) else [extra])):
            raise ValueError(f"extra crops per panorama must be 0 or more, got {extra}")
        if self.val_scenes < 0 or self.test_scenes < 0:
            raise ValueError(
                f"val and test scenes must be 0 or more, got {self.val_scenes} and "
                f"{self.test_scenes}"
            )

    def to_json(self) -> dict:
        d = asdict(self)
        d["effective_heights"] = list(self.effective_heights)
        d["vfov_range"] = list(self.vfov_range)
        return d


def assign_splits(records: list[dict], val_scenes: int, test_scenes: int, seed: int) -> dict:
    """Scene -> split, stratified by source so each split sees every kind of panorama."""
    scenes = sorted({r["scene"] for r in records})
    if val_scenes + test_scenes >= len(scenes):
        raise ValueError(
            f"{len(scenes)} scenes cannot give {val_scenes} validation and "
            f"{test_scenes} test scenes and still leave some for training"
        )
    rng = np.random.default_rng(seed)
    by_source: dict[str, list[str]] = {}
    for s in scenes:
        by_source.setdefault(s.split("-")[0], []).append(s)
    order = []
    for group in by_source.values():
        rng.shuffle(group)
    # Interleave the sources so the first picks spread over them.
    while any(by_source.values()):
        for group in by_source.values():
            if group:
                order.append(group.pop())
    split = {}
    for i, s in enumerate(order):
        split[s] = "test" if i < test_scenes else "val" if i < test_scenes + val_scenes else "train"
    return split


def _supported(cam_vfov: float, pano: Panorama, max_height: int) -> bool:
    """True when the panorama has at least one source pixel per crop pixel at ``max_height``."""
    focal = float(vfov_to_focal(cam_vfov, max_height))
    return focal <= pano.pixels_per_radian()


MAX_UNRESOLVED = 2000  # cameras in a row a panorama cannot resolve before the build gives up


def _make_crop(pano: Panorama, rng: np.random.Generator, cfg: BuildConfig, cameras, stats):
    lo, hi = cfg.effective_heights
    unresolved = 0
    while True:
        c = next(cameras)
        stats["drawn"] += 1
        if not (cfg.vfov_range[0] <= c.vfov <= cfg.vfov_range[1]):
            stats["rejected_vfov_range"] += 1
            continue
        if abs(c.roll) >= cfg.max_abs_roll:
            stats["rejected_roll"] += 1
            continue
        if not _supported(c.vfov, pano, hi):
            stats["rejected_resolution"] += 1
            unresolved += 1
            if unresolved >= MAX_UNRESOLVED:
                need = 2 * math.pi * float(vfov_to_focal(c.vfov, hi))
                raise ValueError(
                    f"{pano.name}: {pano.width} px wide cannot resolve crops {hi} px tall for "
                    f"{MAX_UNRESOLVED} cameras in a row (about {need:.0f} px wide would): give "
                    "a finer panorama or lower --effective-heights"
                )
            continue
        break
    height = int(round(math.exp(rng.uniform(math.log(lo), math.log(hi)))))
    width = max(8, int(round(height * c.aspect)))
    yaw = float(rng.uniform(-math.pi, math.pi))
    cam = Camera.from_vfov(width, height, c.vfov, c.pitch, c.roll)
    crop = crop_from_panorama(pano, cam, yaw)
    image = tonemap(crop, rng) if pano.hdr else np.round(crop * 255).astype(np.uint8)
    rho = float(pitch_to_rho(c.pitch, c.vfov))
    label = {
        "vfov": c.vfov,
        "pitch": c.pitch,
        "roll": c.roll,
        "yaw": yaw,
        "width": width,
        "height": height,
        "aspect": c.aspect,
        "focal_mm": c.focal_mm,
        "rho": rho,
        "rho_clipped": float(np.clip(rho, -cfg.rho_limit, cfg.rho_limit)),
        "rho_saturated": bool(abs(rho) > cfg.rho_limit),
        "source_density": pano.pixels_per_radian() / cam.focal_px,
    }
    return image, label


def _png_bytes(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def _add_member(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size = len(data)
    info.mtime = 0
    tar.addfile(info, io.BytesIO(data))


class _PanoramaCache:
    """Panoramas loaded once each, first checked against the checksum their manifest recorded:
    a file changed since it was fetched would give crops of other pixels under its name."""

    def __init__(self, folder: Path, records=()):
        self.folder, self.cache = folder, {}
        self.sha256 = {r["file"]: r["sha256"] for r in records if r.get("sha256")}

    def __call__(self, file: str) -> Panorama:
        if file not in self.cache:
            path = self.folder / file
            want = self.sha256.get(file)
            if want and path.is_file() and sha256_file(path) != want:
                raise ValueError(
                    f"{path}: not the file its manifest lists (another checksum): fetch it again"
                )
            self.cache[file] = load_panorama(path)
        return self.cache[file]


def shard_crops(path: Path) -> int | None:
    """The number of complete crops (image and label) in a shard; None where it cannot be read
    (cut short, or not a shard)."""
    try:
        with tarfile.open(path) as tar:
            names = [m.name for m in tar]
    except (tarfile.TarError, OSError, EOFError):
        return None
    keys = [n.rsplit(".", 1)[0] for n in names]
    return len(set(keys)) if len(keys) == 2 * len(set(keys)) else None


def check_dataset(folder: str | Path, splits=SPLITS) -> None:
    """``ValueError`` naming the first shard of ``splits`` that is damaged, or a split whose
    shards hold other than the crops ``summary.json`` counts (a shard lost or cut short)."""
    folder = Path(folder)
    summary = json.loads((folder / "summary.json").read_text())
    for split in splits:
        total = 0
        for path in list_shards(folder, split):
            n = shard_crops(path)
            if n is None:
                raise ValueError(
                    f"{path}: damaged (not a complete shard): rerun 'photocal data build' with "
                    "the same settings to rebuild it"
                )
            total += n
        want = summary["splits"][split]["crops"]
        if total != want:
            raise ValueError(
                f"{folder}: its {split} shards hold {total} crops where its summary.json counts "
                f"{want}: rerun 'photocal data build' with the same settings"
            )


def _shard_plan(records, split_of, cfg: BuildConfig) -> dict[str, list[list[tuple[int, int]]]]:
    """split -> list of shards, each a list of (record index, crop index)."""
    plan = {}
    for split in SPLITS:

        def count(r, split=split):
            n = cfg.extra_crops_per_panorama
            if r.get("extra") and isinstance(n, list | tuple):
                n = n[min(r.get("extra_folder", 0), len(n) - 1)]
            if r.get("extra") and n:
                return int(n)
            return int(cfg.crops_per_panorama[split])

        items = [
            (i, k)
            for i, r in enumerate(records)
            if split_of[r["scene"]] == split
            for k in range(count(r))
        ]
        rng = np.random.default_rng([cfg.seed, SPLITS.index(split), 999])
        order = rng.permutation(len(items))  # shards mix panoramas for streaming shuffles
        items = [items[j] for j in order]
        plan[split] = [items[s : s + cfg.shard_size] for s in range(0, len(items), cfg.shard_size)]
    return plan


def _write_shard(
    path: Path,
    items,
    records,
    panos: _PanoramaCache,
    cfg: BuildConfig,
    seed_key,
    stats,
    train: bool = True,
) -> int:
    rng = np.random.default_rng(seed_key)
    # Steep cameras beyond Table 1 are a training device: validation and test stay Table 1,
    # comparable across builds.
    sampler = cfg.sampler if train else replace(cfg.sampler, extreme_pitch_prob=0.0)
    cameras = iter_cameras(rng, sampler)
    with atomic_path(path) as partial, tarfile.open(partial, "w") as tar:
        for n, (ri, k) in enumerate(items):
            rec = records[ri]
            image, label = _make_crop(panos(rec["file"]), rng, cfg, cameras, stats)
            label.update({"file": rec["file"], "scene": rec["scene"], "crop": k})
            key = f"{n:07d}"
            _add_member(tar, key + ".png", _png_bytes(image))
            _add_member(tar, key + ".json", json.dumps(label).encode())
    return len(items)


def build_dataset(
    panoramas: str | Path,
    out: str | Path,
    cfg: BuildConfig | None = None,
    progress: bool = True,
    extra: list[str | Path] = (),
) -> dict:
    """Build (or finish building) a dataset; returns the summary.

    ``extra`` folders (with a manifest, e.g. from ``photocal data render``) add training-only
    panoramas: validation and test stay real scenes, split exactly as without them.
    """
    from tqdm import tqdm

    cfg = cfg or BuildConfig()
    panoramas, out = Path(panoramas), Path(out)
    records = read_manifest(panoramas)
    if not records:
        raise ValueError(f"{panoramas}: the manifest lists no panoramas")
    for r in records:
        if not (panoramas / r["file"]).exists():
            raise ValueError(f"{panoramas / r['file']}: listed in the manifest but missing")
    split_of = assign_splits(records, cfg.val_scenes, cfg.test_scenes, cfg.seed)
    real_scenes = set(split_of)
    # An extra panorama that shows a held-out scene's sky would leak it into training.
    held_out_files = {r["file"] for r in records if split_of[r["scene"]] != "train"}
    left_out = []
    for k, folder in enumerate(map(Path, extra)):
        more = read_manifest(folder)
        for r in more:
            path = (folder / r["file"]).resolve()
            if not path.exists():
                raise ValueError(f"{path}: listed in the manifest but missing")
            if r["scene"] in real_scenes:
                raise ValueError(f"{folder}: scene {r['scene']} is already in the dataset")
            if r.get("sky") in held_out_files:
                left_out.append(r["file"])
                continue
            records.append(
                {**r, "file": str(path), "extra": True, **({"extra_folder": k} if k else {})}
            )
            split_of[r["scene"]] = "train"
    out.mkdir(parents=True, exist_ok=True)
    config = {"build": cfg.to_json(), "panoramas": records}
    cfg_path = out / "config.json"
    if cfg_path.exists():
        saved, now = json.loads(cfg_path.read_text()), json.loads(json.dumps(config))
        if saved != now:
            build, was = now["build"], saved.get("build", {})
            differ = sorted(k for k in build.keys() | was.keys() if build.get(k) != was.get(k))
            if saved.get("panoramas") != now["panoramas"]:
                differ.append("the panorama set")
            raise ValueError(
                f"{out}: holds a dataset built with another config or panorama set "
                f"({', '.join(differ)}); choose a new --out folder"
            )
    cfg_path.write_text(json.dumps(config, indent=1) + "\n")
    (out / "splits.json").write_text(json.dumps(split_of, indent=1, sort_keys=True) + "\n")

    plan = _shard_plan(records, split_of, cfg)
    panos = _PanoramaCache(panoramas, records)
    stats = {"drawn": 0, "rejected_vfov_range": 0, "rejected_roll": 0, "rejected_resolution": 0}
    total = sum(len(s) for shards in plan.values() for s in shards)
    bar = tqdm(
        total=total,
        desc="crops",
        unit="crop",
        disable=not progress,
        file=sys.stderr,
        smoothing=0.05,
    )
    made, t0 = 0, time.perf_counter()
    for split, shards in plan.items():
        for k, items in enumerate(shards):
            path = out / f"{split}-{k:05d}.tar"
            if path.exists() and shard_crops(path) == len(items):
                bar.update(len(items))
                continue
            if path.exists():  # cut short or damaged since: made again, byte for byte
                tqdm.write(f"{path}: damaged, rebuilding it", file=sys.stderr)
            made += _write_shard(
                path,
                items,
                records,
                panos,
                cfg,
                [cfg.seed, SPLITS.index(split), k],
                stats,
                train=split == "train",
            )
            bar.update(len(items))
    bar.close()
    elapsed = time.perf_counter() - t0
    summary = _summarise(out, plan, split_of, cfg)
    if left_out:
        summary["extra_left_out_held_out_sky"] = left_out
    if made:
        summary["last_run"] = {
            "crops_made": made,
            "seconds": round(elapsed, 1),
            "crops_per_second": round(made / max(elapsed, 1e-9), 1),
            "sampler": stats,
        }
    elif (out / "summary.json").exists():
        summary["last_run"] = json.loads((out / "summary.json").read_text()).get("last_run")
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def list_shards(folder: str | Path, split: str) -> list[Path]:
    return sorted(Path(folder).glob(f"{split}-*.tar"))


def decode_png(data: bytes) -> np.ndarray:
    """PNG bytes of a shard -> uint8 RGB image."""
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1].copy()


def iter_shard(path: str | Path, decode: bool = True):
    """Yield ``(image uint8 RGB, label dict)`` from one shard, in order.

    With ``decode=False`` the image stays PNG bytes (for :func:`decode_png`), so samples that
    are skipped or wait in a shuffle buffer cost no decoding and little memory.
    """
    with tarfile.open(path) as tar:
        pending = {}
        for member in tar:
            key, ext = member.name.rsplit(".", 1)
            data = tar.extractfile(member).read()
            pending.setdefault(key, {})[ext] = data
            if len(pending[key]) == 2:
                item = pending.pop(key)
                image = decode_png(item["png"]) if decode else item["png"]
                yield image, json.loads(item["json"])


def sample_crops(folder: str | Path, n: int, split: str = "train", seed: int = 0) -> list:
    """Up to ``n`` crops (uint8 RGB) of a build's ``split``, drawn at random (``seed``): as many
    from each of a few shards as make ``n`` (about 32 a shard), more shards read where those
    hold too few. Raises ``ValueError`` naming a folder without such shards or a broken one."""
    shards = list_shards(folder, split)
    if not shards:
        raise ValueError(f"{folder}: no '{split}' shards in it")
    rng = np.random.default_rng(seed)
    first = min(len(shards), -(-n // 32))  # the shards that should hold enough, read in order
    order = rng.permutation(len(shards))
    order = [*sorted(order[:first]), *order[first:]]
    quota = -(-n // first)
    crops = []
    for i in order:
        if len(crops) >= n:
            break
        try:
            pngs = [png for png, _ in iter_shard(shards[i], decode=False)]
        except (tarfile.TarError, OSError, KeyError, ValueError) as exc:
            raise ValueError(f"{shards[i]}: not a readable shard ({exc})") from None
        take = rng.permutation(len(pngs))[: min(quota, n - len(crops))]
        crops += [decode_png(pngs[j]) for j in sorted(take)]
    return crops


def _shard_labels(path: Path) -> list[dict]:
    with tarfile.open(path) as tar:
        return [json.loads(tar.extractfile(m).read()) for m in tar if m.name.endswith(".json")]


def _summarise(out: Path, plan, split_of, cfg: BuildConfig) -> dict:
    labels = {s: [lab for p in list_shards(out, s) for lab in _shard_labels(p)] for s in SPLITS}
    all_labels = [x for v in labels.values() for x in v]
    summary = {
        "splits": {
            s: {
                "crops": len(labels[s]),
                "scenes": sorted({x["scene"] for x in labels[s]}),
                "shards": len(list_shards(out, s)),
            }
            for s in SPLITS
        },
        "size_bytes": sum(p.stat().st_size for p in out.glob("*.tar")),
    }
    if labels["train"]:
        summary["train_mean_camera"] = mean_camera(labels["train"])
    if all_labels:
        summary["distribution_vs_table1"] = _departure(all_labels, cfg)
    return summary


def mean_camera(labels: list[dict]) -> dict:
    """The mean camera of crop labels, in degrees: the constant-prior baseline."""
    return {
        f"{k}_deg": round(math.degrees(float(np.mean([x[k] for x in labels]))), 4)
        for k in ("vfov", "pitch", "roll")
    }


def _departure(labels: list[dict], cfg: BuildConfig) -> dict:
    """Quantiles of the accepted cameras beside those of Table 1's raw draws."""
    ref = sample_cameras(100_000, np.random.default_rng(12345), cfg.sampler)
    qs = [0.05, 0.25, 0.5, 0.75, 0.95]
    out = {}
    for key, scale in (("vfov", 180 / math.pi), ("pitch", 180 / math.pi), ("roll", 180 / math.pi)):
        got = np.array([x[key] for x in labels]) * scale
        want = ref[key] * scale
        out[f"{key}_deg"] = {
            "quantiles": qs,
            "dataset": np.round(np.quantile(got, qs), 2).tolist(),
            "table1": np.round(np.quantile(want, qs), 2).tolist(),
        }
    asp = np.array([x["aspect"] for x in labels])
    square = sum(p for a, p in zip(cfg.sampler.aspects, cfg.sampler.aspect_probs) if a == 1.0)
    out["portrait_share"] = {
        "dataset": round(float(np.mean(asp < 1)), 3),  # 1:1 not counted
        "table1": round(cfg.sampler.portrait_prob * (1 - square), 3),
    }
    out["rho_saturated_share"] = round(float(np.mean([x["rho_saturated"] for x in labels])), 4)
    return out


def export_labelled_folder(
    panoramas: str | Path,
    dataset: str | Path,
    out: str | Path,
    split: str = "test",
    long_side: int = 640,
    progress: bool = True,
) -> int:
    """Write a split's cameras as unsquashed JPEG crops plus ``labels.json`` (docs/CONVENTIONS.md).

    The crops repeat the cameras and yaws of the split's shards, rendered at ``long_side`` pixels
    on the long side (upsampled and thus soft where the panorama is small).
    """
    from tqdm import tqdm

    from ..imageio import write_image

    if long_side < 8:
        raise ValueError(f"the long side must be 8 pixels or more, got {long_side}")
    panoramas, dataset, out = Path(panoramas), Path(dataset), Path(out)
    if not dataset.is_dir():
        raise ValueError(f"{dataset}: no such dataset folder")
    if not panoramas.is_dir():
        raise ValueError(f"{panoramas}: no such panorama folder")
    shards = list_shards(dataset, split)
    if not shards:
        raise ValueError(f"{dataset}: no {split} shards (build the dataset first)")
    config_path = dataset / "config.json"
    config = json.loads(config_path.read_text()) if config_path.exists() else {}
    # What the folder holds, so that a rerun finishes this export and never mixes in another's
    record = {
        "dataset": sha256_file(config_path) if config_path.exists() else None,
        "split": split,
        "long_side": long_side,
    }
    record_path = out / "export.json"
    if record_path.exists():
        if json.loads(record_path.read_text()) != record:
            raise ValueError(
                f"{out}: holds an export of another dataset, split or --long-side; "
                "choose a new --out folder"
            )
    elif out.is_dir() and any(out.iterdir()):
        raise ValueError(f"{out}: not empty and not an export of this dataset; choose a new folder")
    out.mkdir(parents=True, exist_ok=True)
    record_path.write_text(json.dumps(record, indent=1) + "\n")
    panos = _PanoramaCache(panoramas, config.get("panoramas", ()))
    labels = []
    items = [lab for path in shards for lab in _shard_labels(path)]
    for n, lab in enumerate(
        tqdm(items, desc="export", unit="crop", disable=not progress, file=sys.stderr)
    ):
        aspect = lab["aspect"]
        w, h = (
            (long_side, round(long_side / aspect))
            if aspect >= 1
            else (round(long_side * aspect), long_side)
        )
        name = f"{n:06d}_{Path(lab['file']).stem}.jpg"
        labels.append(
            {
                "file": name,
                "vfov_deg": math.degrees(lab["vfov"]),
                "pitch_deg": math.degrees(lab["pitch"]),
                "roll_deg": math.degrees(lab["roll"]),
                "scene": lab["scene"],
            }
        )
        if (out / name).exists():
            continue
        pano = panos(lab["file"])
        cam = Camera.from_vfov(w, h, lab["vfov"], lab["pitch"], lab["roll"])
        crop = crop_from_panorama(pano, cam, lab["yaw"])
        rng = np.random.default_rng([n, 7])
        image = tonemap(crop, rng) if pano.hdr else crop
        write_image(out / name, image, quality=92)
    (out / "labels.json").write_text(json.dumps(labels, indent=1) + "\n")
    return len(labels)
