"""DDP under torchrun (gloo on the CPU): validation at the last epoch, uneven shards, a crashing rank, and the
backend following the device asked for."""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from bop_fixture import write_tiny_bop

from innovcnn.errors import TrainError
from innovcnn.nets.checkpoints import load_checkpoint
from innovcnn.train import loader as L

TORCHRUN = shutil.which("torchrun", path=str(Path(sys.executable).parent))


@pytest.fixture(scope="module")
def ddp_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("ddp")
    write_tiny_bop(root, n_images=31, split="train_render", seed=5, obj_ids=(1, 2))
    write_tiny_bop(root, n_images=4, split="val", seed=5, obj_ids=(1, 2))
    return root


def _run(tmp_path, data, pvnet: dict, objects=(1,), extra_env=None, timeout=240):
    p = tmp_path / "p.yaml"
    p.write_text(yaml.safe_dump({"output": str(data), "objects": [{"id": o, "mesh": "unused.ply"} for o in objects],
                                 "pvnet": {"batch_size": 8, "height": 48, "width": 64, "net_width": 0.25,
                                           "num_workers": 0, "splits": ["train_render"], "precision": "fp32",
                                           "val_pose": False, **pvnet}}))
    import os
    env = {**os.environ, **(extra_env or {})}
    return subprocess.run([TORCHRUN, "--nproc_per_node", "2", "-m", "innovcnn.cli", "-q", "train", str(p), "--model",
                           "pvnet", "--out", str(tmp_path / "runs")], capture_output=True, text=True,
                          timeout=timeout, env=env)


def test_validation_at_the_last_epoch_finishes_for_two_objects(ddp_data, tmp_path):
    """Validation on rank 0 alone at the last epoch used to leave the other rank in a collective (hang with
    two objects, 'Connection closed by peer' with one). 31 samples on 2 ranks with batch 8: rank shares of 16
    and 15 used to give 2 batches against 1."""
    r = _run(tmp_path, ddp_data, {"epochs": 2, "val_every": 2, "ddp_batch": "per_rank"}, objects=(1, 2))
    assert r.returncode == 0, r.stderr[-3000:]
    for oid in (1, 2):
        rd = tmp_path / "runs" / "pvnet" / f"obj_{oid:06d}"
        ck = load_checkpoint(rd / "checkpoint.pt", "pvnet")
        assert ck["meta"]["epoch"] == 2 and ck["meta"]["step"] == 2 * 2       # 16 samples per rank: 2 batches
        recs = [json.loads(x) for x in (rd / "metrics.jsonl").read_text().splitlines()]
        assert any(rec.get("val") for rec in recs)                           # the last epoch validated
        assert json.loads((rd / "done.json").read_text())["steps"] == 4


@pytest.mark.parametrize("rule,steps,lr", [({}, 4, 1e-3), ({"ddp_batch": "per_rank", "ddp_lr_scale": "linear"}, 2, 2e-3),
                                           ({"ddp_batch": "per_rank", "ddp_lr_scale": "sqrt"}, 2, 2 ** 0.5 * 1e-3)])
def test_the_global_batch_rule(ddp_data, tmp_path, rule, steps, lr):
    """ddp_batch global (the default): batch 8 is the global batch, 4 per rank, as many steps as on one device
    (31 samples padded to 32: 16 per rank, 4 steps) and the same learning rate; per_rank: 8 per rank, half
    the steps, the learning rate scaled as asked."""
    r = _run(tmp_path, ddp_data, {"epochs": 1, "val_every": 0, **rule})
    assert r.returncode == 0, r.stderr[-3000:]
    rd = tmp_path / "runs" / "pvnet" / "obj_000001"
    (rec,) = [json.loads(x) for x in (rd / "metrics.jsonl").read_text().splitlines() if "epoch_loss" in x]
    assert rec["step"] == steps and rec["lr"] == pytest.approx(lr, rel=1e-9)


def test_global_batch_must_divide_over_the_ranks():
    from innovcnn.config import PVNetTrainConfig
    tc = PVNetTrainConfig(batch_size=6)
    assert L.ddp_batch_rule(tc, 1) == (6, 1.0) and L.ddp_batch_rule(tc, 2) == (3, 1.0)
    with pytest.raises(TrainError, match="multiple of the 4 ranks"):
        L.ddp_batch_rule(tc, 4)


def test_run_under_torchrun_generates_on_rank_0_only(tmp_path):
    """`innovcnn run` under torchrun: rank 0 generates while rank 1 waits (two ranks generating the same
    folder used to collide), both train, rank 0 alone evaluates and reports; the process group is ended."""
    from gen_fixture import SMALL_CAM, small_pipeline
    tiny = {"max_steps": 1, "batch_size": 2, "height": 48, "width": 64, "net_width": 0.25, "num_workers": 0,
            "precision": "fp32", "val_every": 0}
    p = small_pipeline(tmp_path, rendered=4, test=2, objects=None, camera=SMALL_CAM,
                       pvnet={**tiny, "objects": [1], "splits": ["train_render"]},
                       innov={**tiny, "objects": [1], "splits": ["train_render"]},
                       evaluate={"objects": [1], "t_max": 1, "overlays": 0})
    r = subprocess.run([TORCHRUN, "--nproc_per_node", "2", "-m", "innovcnn.cli", "-q", "run", str(p)],
                       capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stderr[-3000:]
    printed = [json.loads(x) for x in r.stdout.splitlines() if x.startswith("{")]
    assert len(printed) == 1 and printed[0]["report"].endswith("report.md")      # one report, rank 0's
    assert "generate_s" in printed[0]["timings"]
    assert len(list((tmp_path / "out" / "train_render").rglob("rgb/*.jpg"))) == 8     # 4 per object
    assert (tmp_path / "out_runs" / "innov" / "obj_000001" / "done.json").is_file()


def test_equal_shards():
    for n, world, batch in ((31, 2, 8), (1, 2, 8), (33, 4, 8), (64, 2, 8)):
        per = [L.epoch_batches(n, batch, 0, 3, r, world) for r in range(world)]
        assert len({len(b) for b in per}) == 1, (n, world)
        assert len({tuple(len(x) for x in b) for b in per}) == 1
        seen = set(int(i) for b in per for x in b for i in x)
        assert seen <= set(range(n))
    assert [list(b) for b in L.epoch_batches(10, 4, 0, 0, 0, 1)] == \
        [list(b) for b in L.epoch_batches(10, 4, 0, 0, 0, 1)]
    # one process: the batches are those of the unpadded permutation
    import numpy as np
    perm = np.random.default_rng([0, 0, 7]).permutation(10)
    assert [list(b) for b in L.epoch_batches(10, 4, 0, 0, 0, 1)] == [list(perm[:4]), list(perm[4:8])]


def test_a_crashing_rank_leaves_no_done_marker(ddp_data, tmp_path):
    """Rank 1 fails in its first step; rank 0 must not mark the object done."""
    crash = tmp_path / "sitecustomize.py"
    crash.write_text("import os\n"
                     "if os.environ.get('RANK') == '1':\n"
                     "    import innovcnn.nets.losses as L\n"
                     "    def boom(*a, **k):\n"
                     "        raise RuntimeError('rank 1 fails')\n"
                     "    L.pvnet_loss = boom\n"
                     "    import innovcnn.train.steps as S\n"
                     "    S.pvnet_loss = boom\n")
    import os
    r = _run(tmp_path, ddp_data, {"epochs": 2, "val_every": 0},
             extra_env={"PYTHONPATH": f"{tmp_path}:{os.environ.get('PYTHONPATH', '')}"}, timeout=180)
    assert r.returncode != 0
    assert not (tmp_path / "runs" / "pvnet" / "obj_000001" / "done.json").exists()


def test_cpu_device_takes_gloo_even_when_cuda_exists(monkeypatch):
    calls = {}
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(torch.cuda, "set_device", lambda d: calls.setdefault("set_device", d))
    monkeypatch.setattr(torch.distributed, "is_initialized", lambda: False)
    monkeypatch.setattr(torch.distributed, "init_process_group", lambda backend: calls.setdefault("backend", backend))
    monkeypatch.setattr(torch.distributed, "get_rank", lambda: 1)
    rank, world, dev = L.init_distributed(torch.device("cpu"))
    assert (rank, world, dev.type) == (1, 2, "cpu")
    assert calls == {"backend": "gloo"}                        # no set_device
    calls.clear()
    rank, world, dev = L.init_distributed(torch.device("cuda"))
    assert dev == torch.device("cuda", 0)                      # LOCAL_RANK 1 on a 1-GPU view: ordinal 1 % 1
    assert calls == {"set_device": torch.device("cuda", 0), "backend": "nccl"}


def test_loader_workers_follow_the_cores_per_rank(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(16)))
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    assert L.loader_workers(3) == 3 and L.loader_workers(0) == 0
    assert L.loader_workers(-1) == 15
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "4")
    assert L.loader_workers(-1) == 3
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    assert L.loader_workers(-1) == 1
