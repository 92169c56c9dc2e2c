"""Training: a tiny PVNet learns, checkpoints resume at the same step, bad checkpoints are refused."""
import dataclasses

import pytest
import torch
from bop_fixture import write_tiny_bop

from innovcnn.config import InnovTrainConfig, PVNetTrainConfig, learning_rate
from innovcnn.errors import TrainError
from innovcnn.nets.checkpoints import load_checkpoint
from innovcnn.train.loop import train


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    write_tiny_bop(root, n_images=64, split="train_render", seed=3)
    write_tiny_bop(root, n_images=8, split="test", seed=3, scene_id=0)
    return root


def _cfg(**kw):
    base = dict(epochs=100, batch_size=8, lr=3e-3, lr_min=3e-3, height=64, width=80, splits=["train_render"], num_workers=0,
                val_every=0, net_width=0.25)
    base.update(kw)
    c = PVNetTrainConfig(**base)
    c.augment = dataclasses.replace(c.augment, enable=False)
    return c


def test_learning_rate_schedules():
    c = InnovTrainConfig()                                          # the paper: x0.85 every 10 epochs
    assert (c.lr_schedule, c.batch_size, c.epochs) == ("paper", 64, 50)
    assert learning_rate(c, 0) == pytest.approx(1e-3)
    assert learning_rate(c, 10) == pytest.approx(0.85e-3)
    assert learning_rate(c, 25) == pytest.approx(1e-3 * 0.85 ** 2)
    assert learning_rate(c, 10_000) == pytest.approx(1e-5)          # the floor
    h = PVNetTrainConfig()                                          # clean-pvnet: halved every 20 epochs
    assert (h.lr_schedule, h.batch_size, h.epochs) == ("halve", 32, 240)
    assert learning_rate(h, 19) == pytest.approx(1e-3) and learning_rate(h, 20) == pytest.approx(5e-4)
    assert learning_rate(h, 100) == pytest.approx(1e-3 * 0.5 ** 5)
    assert learning_rate(h, 239) == pytest.approx(1e-5)           # 0.5 ** 11 is below the floor


@pytest.mark.parametrize("sched", ["paper", "step", "halve", "cosine"])
def test_schedule_reaches_its_floor_at_max_steps(sched):
    c = dataclasses.replace(PVNetTrainConfig(), lr_schedule=sched, max_steps=1000, lr=1e-3, lr_min=1e-5)
    lrs = [learning_rate(c, 0, s) for s in range(1000)]
    assert lrs[0] == pytest.approx(1e-3)
    assert lrs[-1] == pytest.approx(1e-5)                          # the floor at the last step
    assert all(a >= b - 1e-15 for a, b in zip(lrs, lrs[1:]))       # never rises
    assert lrs[500] > 1e-5 * 1.01                                   # and not at the floor half-way
    w = dataclasses.replace(c, warmup_steps=100)
    assert learning_rate(w, 0, 0) == pytest.approx(1e-4)            # warm-up from lr / 10
    assert learning_rate(w, 0, 50) == pytest.approx(0.55 * learning_rate(c, 0, 50))


def test_applied_learning_rate_follows_the_schedule(tiny_data, tmp_path, monkeypatch):
    """The optimiser's learning rate at every step is the schedule's (not only computed: applied)."""
    seen = []
    orig = torch.optim.Adam.step

    def spy(self, *a, **k):
        seen.append(self.param_groups[0]["lr"])
        return orig(self, *a, **k)

    monkeypatch.setattr(torch.optim.Adam, "step", spy)
    c = _cfg(max_steps=16, lr_schedule="cosine", lr=1e-3, lr_min=1e-5, warmup_steps=4)
    train("pvnet", tiny_data, tmp_path, 1, c, progress=False)
    assert len(seen) == 16
    assert seen == pytest.approx([learning_rate(c, 0, s) for s in range(16)], rel=1e-12)
    assert seen[-1] == pytest.approx(1e-5)


def test_tiny_pvnet_loss_halves(tiny_data, tmp_path):
    torch.set_num_threads(2)
    s = train("pvnet", tiny_data, tmp_path, 1, _cfg(max_steps=50), progress=False)
    assert s["steps"] == 50
    assert s["last_loss"] < 0.5 * s["first_loss"], s
    ck = load_checkpoint(tmp_path / "pvnet" / "obj_000001" / "checkpoint.pt", "pvnet")
    assert ck["meta"]["step"] == 50 and ck["meta"]["num_keypoints"] == 9


def test_resume_continues_from_same_step(tiny_data, tmp_path, monkeypatch):
    """A run killed in its second epoch resumes from the checkpoint of the first (step 8) to the same weights
    as an uninterrupted run; the cosine schedule makes any misplaced step visible."""
    import innovcnn.train.steps as T
    a, b = tmp_path / "a", tmp_path / "b"
    cfg = _cfg(max_steps=12, lr_schedule="cosine", lr_min=1e-5)
    train("pvnet", tiny_data, a, 1, cfg, progress=False)                    # uninterrupted: 12 steps
    calls = []
    real = T.backward_step

    def dies_at_step_10(*args, **kw):
        calls.append(1)
        if len(calls) == 10:
            raise KeyboardInterrupt("killed")
        return real(*args, **kw)

    monkeypatch.setattr(T, "backward_step", dies_at_step_10)
    with pytest.raises(KeyboardInterrupt):
        train("pvnet", tiny_data, b, 1, cfg, progress=False)                # 8 batches an epoch: saved at 8
    monkeypatch.setattr(T, "backward_step", real)
    assert load_checkpoint(b / "pvnet" / "obj_000001" / "checkpoint.pt")["meta"]["step"] == 8
    with pytest.raises(TrainError, match="cannot resume with other settings"):
        train("pvnet", tiny_data, b, 1, _cfg(max_steps=13), resume=True, progress=False)
    with pytest.raises(TrainError, match="--resume"):
        train("pvnet", tiny_data, b, 1, cfg, progress=False)
    s = train("pvnet", tiny_data, b, 1, cfg, resume=True, progress=False)
    assert s["steps"] == 12
    wa = load_checkpoint(a / "pvnet" / "obj_000001" / "checkpoint.pt")["model"]
    wb = load_checkpoint(b / "pvnet" / "obj_000001" / "checkpoint.pt")["model"]
    for k in wa:
        assert torch.allclose(wa[k].float(), wb[k].float(), atol=1e-5), k


def test_bad_checkpoints_are_refused(tiny_data, tmp_path):
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint at all")
    with pytest.raises(TrainError, match="corrupt.pt"):
        load_checkpoint(corrupt)
    foreign = tmp_path / "foreign.pt"
    torch.save({"conv1.weight": torch.zeros(1)}, foreign)
    with pytest.raises(TrainError, match="not an innovcnn checkpoint"):
        load_checkpoint(foreign)
    with pytest.raises(TrainError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    train("pvnet", tiny_data, tmp_path / "r", 1, _cfg(max_steps=1), progress=False)
    with pytest.raises(TrainError, match="expected 'innov'"):
        load_checkpoint(tmp_path / "r" / "pvnet" / "obj_000001" / "checkpoint.pt", "innov")


def test_dataset_errors_surface(tiny_data, tmp_path):
    with pytest.raises(ValueError, match="train_fuse"):
        train("pvnet", tiny_data, tmp_path, 1, _cfg(splits=["train_fuse"], max_steps=1), progress=False)
    with pytest.raises(ValueError, match="object 7|objects"):
        train("pvnet", tiny_data, tmp_path, 7, _cfg(max_steps=1), progress=False)


def _icfg(**kw):
    c = InnovTrainConfig(epochs=100, batch_size=4, lr=1e-3, height=64, width=80, splits=["train_render"],
                         num_workers=0, val_every=0, init="gt_noise", noise=0.02, **kw)
    c.net_width = 0.25
    c.augment = dataclasses.replace(c.augment, enable=False)
    return c


def test_tiny_innovation_loss_falls(tiny_data, tmp_path):
    torch.manual_seed(0)
    s = train("innov", tiny_data, tmp_path, 1, _icfg(max_steps=40), progress=False)
    assert s["steps"] == 40
    assert s["last_loss"] < 0.7 * s["first_loss"], s


def test_innovation_from_pvnet_needs_checkpoint(tiny_data, tmp_path):
    c = _icfg(max_steps=2)
    c.init = "pvnet"
    with pytest.raises(TrainError, match="PVNet checkpoint"):
        train("innov", tiny_data, tmp_path, 1, c, progress=False)
    train("pvnet", tiny_data, tmp_path, 1, _cfg(max_steps=2), progress=False)
    s = train("innov", tiny_data, tmp_path, 1, c, pvnet_ckpt=tmp_path / "pvnet" / "obj_000001" / "checkpoint.pt",
              progress=False)
    assert s["steps"] == 2


def test_ddp_with_torchrun_splits_the_data(tiny_data, tmp_path):
    """WORLD_SIZE > 1 (torchrun, gloo on CPU): each rank takes its share of every epoch and batch, rank 0 saves."""
    import shutil
    import subprocess
    import sys

    import yaml
    torchrun = shutil.which("torchrun", path=str(__import__("pathlib").Path(sys.executable).parent))
    p = tmp_path / "p.yaml"
    p.write_text(yaml.safe_dump({"output": str(tiny_data), "objects": [{"id": 1, "mesh": "unused.ply"}],
                                 "pvnet": {"epochs": 2, "batch_size": 8, "height": 64, "width": 80, "net_width": 0.25,
                                           "num_workers": 0, "val_every": 0, "splits": ["train_render"]}}))
    r = subprocess.run([torchrun, "--nproc_per_node", "2", "-m", "innovcnn.cli", "-q", "train", str(p), "--model",
                        "pvnet", "--out", str(tmp_path / "runs")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    ck = load_checkpoint(tmp_path / "runs" / "pvnet" / "obj_000001" / "checkpoint.pt", "pvnet")
    # batch 8 is the global batch (ddp_batch: global): 4 per rank, as many steps as on one device
    assert ck["meta"]["epoch"] == 2 and ck["meta"]["step"] == 2 * (64 // 8)


def test_persistent_workers_give_the_in_process_batches(tiny_data, tmp_path):
    """DataLoader workers that live across epochs draw each epoch's augmentation ((epoch, index) keys), so two
    workers train the very weights that loading in this process does, past an epoch boundary. The intra-op
    threads are pinned: num_threads 0 would give the in-process run two threads and the one with two workers one,
    and a different thread count may sum the convolutions' floats in another order."""
    c0 = _cfg(max_steps=10, num_workers=0, num_threads=1)
    c0.augment = dataclasses.replace(c0.augment, enable=True)
    c2 = dataclasses.replace(c0, num_workers=2)
    train("pvnet", tiny_data, tmp_path / "w0", 1, c0, progress=False)          # 8 batches an epoch: 2 epochs
    train("pvnet", tiny_data, tmp_path / "w2", 1, c2, progress=False)
    wa = load_checkpoint(tmp_path / "w0" / "pvnet" / "obj_000001" / "checkpoint.pt")["model"]
    wb = load_checkpoint(tmp_path / "w2" / "pvnet" / "obj_000001" / "checkpoint.pt")["model"]
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


def test_validation_reads_val_and_writes_its_record(tmp_path):
    """val_every_steps validates on the `val` split (never `test`) through the evaluation's path and writes
    loss, mask IoU, field cosine, ADD(-S), AUC and the training time without validation."""
    import json

    root = tmp_path / "d"
    write_tiny_bop(root, n_images=16, split="train_render", seed=3)
    write_tiny_bop(root, n_images=3, split="val", seed=8)
    c = _cfg(max_steps=4, val_every_steps=2, val_images=3, batch_size=4)
    train("pvnet", root, tmp_path / "r", 1, c, progress=False)
    recs = [json.loads(x) for x in (tmp_path / "r" / "pvnet" / "obj_000001" / "metrics.jsonl").read_text().splitlines()]
    vals = [r for r in recs if r.get("val")]
    assert [r["step"] for r in vals] == [2, 4]
    for r in vals:
        v = r["val"]
        assert v["images"] == 3 and 0 <= v["mask_iou"] <= 1 and -1 <= v["field_cos"] <= 1
        assert 0 <= v["add_s"] <= 100 and 0 <= v["auc"] <= 1 and r["train_s"] > 0
    assert all("lr" in r for r in recs)
    # no val split: validation is skipped, never done on test
    root2 = tmp_path / "d2"
    write_tiny_bop(root2, n_images=16, split="train_render", seed=3)
    write_tiny_bop(root2, n_images=3, split="test", seed=8)
    train("pvnet", root2, tmp_path / "r2", 1, c, progress=False)
    recs2 = [json.loads(x) for x in (tmp_path / "r2" / "pvnet" / "obj_000001" / "metrics.jsonl").read_text().splitlines()]
    assert not any(r.get("val") for r in recs2)
