"""DDP under torchrun (gloo on the CPU): validation at the last epoch, uneven shards, a crashing rank, and the
backend following the device asked for."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from bop_fixture import write_tiny_bop
from innovcnn import train as T
from innovcnn.train import load_checkpoint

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
    r = _run(tmp_path, ddp_data, {"epochs": 2, "val_every": 2}, objects=(1, 2))
    assert r.returncode == 0, r.stderr[-3000:]
    for oid in (1, 2):
        rd = tmp_path / "runs" / "pvnet" / f"obj_{oid:06d}"
        ck = load_checkpoint(rd / "checkpoint.pt", "pvnet")
        assert ck["meta"]["epoch"] == 2 and ck["meta"]["step"] == 2 * 2       # 16 samples per rank: 2 batches
        recs = [json.loads(x) for x in (rd / "metrics.jsonl").read_text().splitlines()]
        assert any(rec.get("val") for rec in recs)                           # the last epoch validated
        assert json.loads((rd / "done.json").read_text())["steps"] == 4


def test_equal_shards():
    for n, world, batch in ((31, 2, 8), (1, 2, 8), (33, 4, 8), (64, 2, 8)):
        per = [T._epoch_batches(n, batch, 0, 3, r, world) for r in range(world)]
        assert len({len(b) for b in per}) == 1, (n, world)
        assert len({tuple(len(x) for x in b) for b in per}) == 1
        seen = set(int(i) for b in per for x in b for i in x)
        assert seen <= set(range(n))
    assert [list(b) for b in T._epoch_batches(10, 4, 0, 0, 0, 1)] == \
        [list(b) for b in T._epoch_batches(10, 4, 0, 0, 0, 1)]
    # one process: the batches are those of the unpadded permutation
    import numpy as np
    perm = np.random.default_rng([0, 0, 7]).permutation(10)
    assert [list(b) for b in T._epoch_batches(10, 4, 0, 0, 0, 1)] == [list(perm[:4]), list(perm[4:8])]


def test_a_crashing_rank_leaves_no_done_marker(ddp_data, tmp_path):
    """Rank 1 fails in its first step; rank 0 must not mark the object done."""
    crash = tmp_path / "sitecustomize.py"
    crash.write_text("import os\n"
                     "if os.environ.get('RANK') == '1':\n"
                     "    import innovcnn.losses as L\n"
                     "    def boom(*a, **k):\n"
                     "        raise RuntimeError('rank 1 fails')\n"
                     "    L.pvnet_loss = boom\n"
                     "    import innovcnn.train as T\n"
                     "    T.pvnet_loss = boom\n")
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
    rank, world, dev = T._distributed(torch.device("cpu"))
    assert (rank, world, dev.type) == (1, 2, "cpu")
    assert calls == {"backend": "gloo"}                        # no set_device
    calls.clear()
    rank, world, dev = T._distributed(torch.device("cuda"))
    assert dev == torch.device("cuda", 0)                      # LOCAL_RANK 1 on a 1-GPU view: ordinal 1 % 1
    assert calls == {"set_device": torch.device("cuda", 0), "backend": "nccl"}
