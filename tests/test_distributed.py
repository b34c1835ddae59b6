"""Data-parallel training under torchrun: two CPU processes against one."""

import json
import subprocess
import sys

import pytest
import torch

from photocal.data.build import BuildConfig, build_dataset
from photocal.training.distributed import resolve_device

# A short run that learns (median errors fall well within 48 steps) on 9 training scenes.
RUN = ["pretrained=false", "input_size=64", "batch_size=8", "val_every=12",
       "checkpoint_every=12", "workers=0", "threads=1", "epochs=10", "patience=100",
       "lr=0.003"]  # fmt: skip


@pytest.fixture(scope="module")
def dataset(twelve_panos, tmp_path_factory):
    out = tmp_path_factory.mktemp("ds12")
    cfg = BuildConfig(
        seed=1,
        crops_per_panorama={"train": 16, "val": 16, "test": 2},
        val_scenes=2,
        test_scenes=1,
        shard_size=10,
    )
    build_dataset(twelve_panos, out, cfg, progress=False)
    return out


def _train(data, out, steps: int, nproc: int) -> subprocess.CompletedProcess:
    launcher = [sys.executable, "-m"]
    if nproc > 1:
        launcher += ["torch.distributed.run", "--standalone", f"--nproc-per-node={nproc}", "-m"]
    cmd = [*launcher, "photocal.cli", "train", "--data", str(data), "--out", str(out),
           "--device", "cpu", "-q", "--set", *RUN, f"max_steps={steps}"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


def _metrics(run) -> list[dict]:
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]


def _error(m: dict) -> float:
    """Mean absolute error over the validation crops, summed over roll, pitch and vfov."""
    return m["roll_mean_deg"] + m["pitch_mean_deg"] + m["vfov_mean_deg"]


def test_two_processes_resume_and_learn_as_one_does(dataset, tmp_path):
    two, one = tmp_path / "two", tmp_path / "one"
    _train(dataset, two, 24, nproc=2)
    assert [m["step"] for m in _metrics(two)] == [12, 18, 24]  # 144 crops / 8 = 18 an epoch
    resumed = _train(dataset, two, 48, nproc=2)
    assert "resuming" in resumed.stderr and "at step 24" in resumed.stderr
    assert [m["step"] for m in _metrics(two)] == [12, 18, 24, 36, 48]
    assert (two / "best.safetensors").exists()

    _train(dataset, one, 48, nproc=1)
    first, last_two, last_one = _metrics(one)[0], _metrics(two)[-1], _metrics(one)[-1]
    assert _error(last_one) < 0.95 * _error(first)  # the comparison is between runs that learn
    assert abs(_error(last_two) - _error(last_one)) <= 0.05 * _error(last_one)
    # the validation loss moves more with the seed: 14.8-15.1 over three one-process seeds,
    # 14.4-15.6 over two two-process ones (docs/SCALING.md)
    assert abs(last_two["loss"] - last_one["loss"]) <= 0.10 * last_one["loss"]


def test_a_global_batch_that_does_not_split_is_refused(dataset, tmp_path):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2",
           "-m", "photocal.cli", "train", "--data", str(dataset), "--out", str(tmp_path / "r"),
           "--device", "cpu", "-q", "--set", *RUN, "batch_size=7", "max_steps=1"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode != 0
    assert "error: batch_size 7 (the global batch) does not split evenly over 2" in done.stderr


@pytest.mark.parametrize("workers", [0, 2])
def test_ranks_share_an_epoch_without_overlap(dataset, workers):
    """Two ranks (each with its loader workers) pass every training crop once between them."""
    from torch.utils.data import DataLoader

    from photocal.data.dataset import ShardStream, collate
    from photocal.preprocess import Preprocess

    def keys(rank: int, world: int, skip: int = 0) -> list:
        stream = ShardStream(dataset, "train", Preprocess(input_size=32), augment=False,
                             shuffle=True, seed=5, buffer=4)  # fmt: skip
        stream.epoch, stream.skip, stream.rank, stream.world = 2, skip, rank, world
        loader = DataLoader(stream, batch_size=4, collate_fn=collate, num_workers=workers)
        return [(round(x["rho"], 6), round(x["vfov"], 6)) for _, labels in loader for x in labels]

    alone, first, second = keys(0, 1), keys(0, 2), keys(1, 2)
    assert len(alone) == 144 and len(set(alone)) == 144
    assert not set(first) & set(second) and sorted(first + second) == sorted(alone)
    assert abs(len(first) - len(second)) <= 8  # an even share: the shards hold 10 crops each
    # resuming mid-epoch: 40 crops seen over both ranks skips 20 of each rank's share
    resumed = keys(0, 2, skip=40)
    assert len(resumed) == len(first) - 20 and set(resumed) <= set(first)


def test_device_names():
    assert resolve_device("cpu") == torch.device("cpu")
    if torch.cuda.is_available():
        assert resolve_device("auto").type == "cuda"
        assert resolve_device("cuda", local_rank=0) == torch.device("cuda", 0)
    else:
        assert resolve_device("auto") == torch.device("cpu")
        with pytest.raises(ValueError, match="no CUDA GPU"):
            resolve_device("cuda")
    with pytest.raises(ValueError, match="expected auto, cpu, cuda or cuda:N"):
        resolve_device("tpu")


def test_mixed_precision_trains_and_saves_a_full_precision_checkpoint(dataset, tmp_path):
    from photocal.model import load_checkpoint
    from photocal.training.train import resolve_config, train

    sets = [*RUN, "max_steps=6", "val_every=6", "amp=true"]
    best = train(resolve_config(sets, data=str(dataset), out=str(tmp_path)), progress=False)
    assert 0 < best["loss"] < 30 and best["n"] == 32
    model = load_checkpoint(tmp_path / "best.safetensors")[0]
    assert all(p.dtype == torch.float32 and torch.isfinite(p).all() for p in model.parameters())
