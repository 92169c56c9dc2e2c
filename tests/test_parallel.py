"""Parallel, resumable, distributable generation: the same dataset, byte for byte, whatever the number of
workers, the backend (loky, dask) or interruptions (SIGKILL, disk full); orphaned workers of a killed run
cannot touch a folder that a later run owns; a dask scheduler that does not answer fails fast.

Every generation here is the same small pipeline: objects 1 and 2, 20 rendered images each, 40 fused
(when datagen.fusion.compose is present), 40 test images, at 320x240 (LINEMOD's K scaled by 1/2), scenes of 10
images in shards of 5, so 24 shards run in parallel.
"""
import errno
import importlib.util
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections import namedtuple
from pathlib import Path

import pytest
import yaml
from gen_fixture import small_pipeline

from datagen.bop import writer
from datagen.bop.runlock import RUN_FILE, GenerationError
from datagen.config.pipeline import LINEMOD_K, OUTPUT_NEUTRAL_KEYS, load_pipeline
from datagen.run import shards as shardmod
from datagen.run.cluster import DEFAULT_TIMEOUT_S, ENV_TIMEOUT, ClusterError, connect_timeout
from datagen.run.generate import generate
from datagen.run.shards import plan_shards, run_shard

pytestmark = pytest.mark.gl

HAVE_FUSE = importlib.util.find_spec("datagen.fusion.compose") is not None
SCALE = 0.5
COUNTS = {"train_render": 40, "train_fuse": 40 if HAVE_FUSE else 0, "test": 40}


def scaled_K(K, s):
    """K for an image scaled by ``s``, pixel centres at integers: f' = f s, c' = (c + 0.5) s - 0.5."""
    (fx, _, cx), (_, fy, cy), _ = K
    return [[fx * s, 0.0, (cx + 0.5) * s - 0.5], [0.0, fy * s, (cy + 0.5) * s - 0.5], [0.0, 0.0, 1.0]]


def pipeline(tmp: Path, name: str, workers: int = 1, backend: str = "loky", **sections) -> Path:
    return small_pipeline(tmp, rendered=20, fused=COUNTS["train_fuse"], test=40, name=name,
                          camera={"width": 320, "height": 240, "K": scaled_K(LINEMOD_K, SCALE)},
                          generate={"workers": workers, "backend": backend, "scene_size": 10, "shard_size": 5},
                          **sections)


def files(root: Path) -> dict:
    return {p.relative_to(root).as_posix(): p for p in sorted(root.rglob("*")) if p.is_file()}


def flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(flat(v, f"{prefix}{k}."))
        else:
            out[prefix + str(k)] = v
    return out


def assert_no_leftovers(root: Path) -> None:
    names = [p.name for p in root.rglob("*")]
    assert not [n for n in names if n.endswith(".tmp") or n.startswith(".done_") or n == RUN_FILE], names


def assert_same_dataset(ref: Path, other: Path) -> None:
    """Every file byte-identical, except dataset.yaml, which may differ in versions and run-only keys."""
    fa, fb = files(ref), files(other)
    assert sorted(fa) == sorted(fb)
    for rel, p in fa.items():
        if rel != "dataset.yaml":
            assert p.read_bytes() == fb[rel].read_bytes(), rel
    ya, yb = (yaml.safe_load((r / "dataset.yaml").read_text()) for r in (ref, other))
    ya.pop("versions"), yb.pop("versions")
    a, b = flat(ya), flat(yb)
    differ = {k for k in set(a) | set(b) if a.get(k) != b.get(k)}
    assert differ <= {f"config.{k}" for k in OUTPUT_NEUTRAL_KEYS}, differ
    assert_no_leftovers(other)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("parallel")


@pytest.fixture(scope="module")
def reference(work):
    """One worker, in this process."""
    cfg = load_pipeline(pipeline(work, "one.yaml", workers=1))
    summary = generate(cfg, out=work / "ref", progress=False)
    return work / "ref", cfg, summary


def test_reference_covers_every_split_in_many_shards(reference):
    root, cfg, summary = reference
    assert summary["images"] == {k: v for k, v in COUNTS.items() if v}
    assert len(plan_shards(cfg)) == (24 if HAVE_FUSE else 16)
    for split, n in COUNTS.items():
        if n:
            ims = list(root.glob(f"{split}/*/rgb/*.jpg"))
            assert len(ims) == n
    assert sorted(p.name for p in (root / "train_render").iterdir()) == ["001000", "001001", "002000", "002001"]
    assert_no_leftovers(root)


def test_two_loky_workers_write_the_same_bytes(reference, work):
    ref, _, _ = reference
    cfg = load_pipeline(pipeline(work, "two.yaml", workers=2))
    summary = generate(cfg, out=work / "two", progress=False)
    assert len(summary["workers"]) == 2 and sum(w["shards"] for w in summary["workers"]) == len(plan_shards(cfg))
    assert_same_dataset(ref, work / "two")


def test_dask_local_cluster_same_bytes_threads_and_one_renderer_per_worker(reference, work, monkeypatch):
    distributed = pytest.importorskip("distributed")
    ref, _, _ = reference
    monkeypatch.delenv("LP_NUM_THREADS", raising=False)    # so the workers' value can only come from datagen
    cfg = load_pipeline(pipeline(work, "dask.yaml", workers=2, backend="dask"))
    summary = generate(cfg, out=work / "dask", progress=False)
    assert_same_dataset(ref, work / "dask")
    workers = summary["workers"]
    assert len(workers) == 2 and os.getpid() not in [w["pid"] for w in workers]
    expected = str(max(1, (os.cpu_count() or 1) // 2))
    assert all(w["lp_num_threads"] == expected for w in workers), workers
    assert all(w["renderers"] == 1 for w in workers), workers      # one renderer per process, reused
    assert all(w["shards"] > 1 for w in workers), workers
    # the LocalCluster is closed: no default client, worker processes gone
    with pytest.raises(ValueError):
        distributed.default_client()
    deadline = time.monotonic() + 10
    while any(_alive(w["pid"]) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(w["pid"]) for w in workers)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _descendants(pid: int) -> list:
    out, stack = [], [pid]
    while stack:
        p = stack.pop()
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                kids = [int(c) for c in (task / "children").read_text().split()]
            except OSError:
                kids = []
            out += kids
            stack += kids
    return out


def _cli(*args, env=None, **kw):
    return subprocess.run([sys.executable, "-m", "datagen.cli", "-q", *map(str, args)], capture_output=True,
                          text=True, env=env, **kw)


def test_sigkill_then_resume_is_byte_identical(reference, work):
    ref, _, _ = reference
    p = pipeline(work, "kill.yaml", workers=2)
    out = work / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "datagen.cli", "-q", "generate", str(p), "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    orphans = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if list(out.glob("*/.*.tmp/.done_*.json")) or list(out.glob("*/[0-9]*/scene_gt.json")):
                break
            time.sleep(0.01)
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        orphans = _descendants(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)          # the parent only: its loky workers are orphans now
        proc.wait()
        deadline = time.monotonic() + 10            # they notice at their next owner check (0.25 s) and end
        while time.monotonic() < deadline and any(_alive(pid) for pid in orphans):
            time.sleep(0.05)
        assert orphans and not [pid for pid in orphans if _alive(pid)], "orphaned workers still running"
        finished = list(out.glob("*/[0-9]*/scene_gt.json"))
        assert len(finished) < len(list(ref.glob("*/[0-9]*/scene_gt.json"))), "killed too late to test resume"
        assert (out / RUN_FILE).is_file()
        r = _cli("generate", p, "--out", out, "--resume", timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        time.sleep(0.5)                           # an orphan's last check comes after its current image
        assert_same_dataset(ref, out)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for pid in orphans:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)


def test_orphaned_shard_stops_when_another_run_owns_the_folder(reference, work):
    _, cfg, _ = reference
    root = work / "owned"
    root.mkdir()
    (root / RUN_FILE).write_text('{"run_id": "new-run", "pid": 1, "host": "elsewhere"}')
    shard = plan_shards(cfg)[0]
    with pytest.raises(GenerationError, match="taken over by another run"):
        run_shard(cfg, str(root), shard, run_id="old-run")
    assert sorted(p.name for p in root.iterdir()) == [RUN_FILE]          # nothing written


def test_folder_in_use_by_a_live_run_is_refused(reference, work):
    _, cfg, _ = reference
    root = work / "busy"
    root.mkdir()
    sleeper = subprocess.Popen(["sleep", "60"])
    try:
        (root / RUN_FILE).write_text(f'{{"run_id": "x", "pid": {sleeper.pid}, "host": "{socket.gethostname()}"}}')
        with pytest.raises(GenerationError, match=f"in use by another datagen run \\(pid {sleeper.pid}\\)"):
            generate(cfg, out=root, resume=True, progress=False)
    finally:
        sleeper.kill()
        sleeper.wait()
    assert sorted(p.name for p in root.iterdir()) == [RUN_FILE]


def _finished_scenes_match(ref: Path, root: Path) -> int:
    scenes = [s for s in root.glob("*/[0-9]*") if s.is_dir()]
    for s in scenes:
        rel = s.relative_to(root)
        fa, fb = files(ref / rel), files(s)
        assert sorted(fa) == sorted(fb) and all(fa[k].read_bytes() == fb[k].read_bytes() for k in fa), rel
    return len(scenes)


def test_low_disk_estimate_stops_keeps_finished_scenes_and_resumes(reference, work, monkeypatch):
    ref, cfg, _ = reference
    root = work / "lowdisk"
    usage = namedtuple("usage", "total used free")
    calls = []

    def fake_usage(path):
        calls.append(path)
        return usage(10 ** 12, 0, 10 ** 12 if len(calls) <= 4 else 999)

    monkeypatch.setattr(shutil, "disk_usage", fake_usage)
    with pytest.raises(GenerationError, match=r"not enough disk space: about [\d.]+ [kMG]?B still needed for "
                                              r"\d+ images \([\d.]+ [kM]?B each.*, 999 B free.*--resume"):
        generate(cfg, out=root, progress=False)
    monkeypatch.undo()
    assert _finished_scenes_match(ref, root) >= 2
    s = generate(cfg, out=root, resume=True, progress=False)
    assert s["already_done"] >= 20
    assert_same_dataset(ref, root)


@pytest.mark.parametrize("how", ["enospc", "short_write"])
def test_disk_full_stops_with_clear_error_and_resumes(reference, work, monkeypatch, how):
    ref, cfg, _ = reference
    root = work / f"full_{how}"
    if how == "enospc":
        real, n = shardmod.write_frame, []

        def failing(scene, im_id, frame, q):
            n.append(im_id)
            if len(n) == 18:
                raise OSError(errno.ENOSPC, "No space left on device", str(scene))
            return real(scene, im_id, frame, q)

        monkeypatch.setattr(shardmod, "write_frame", failing)      # what a shard writes its frames with
        where = r"\.001001\.tmp \(No space left on device\)"
    else:                     # the file opens, then its write fails: an OSError that names no file
        real, n = Path.write_bytes, []

        def failing(path, data):
            if "/depth/" in str(path):
                n.append(path)
                if len(n) >= 18:
                    with open(path, "wb"):
                        pass
                    raise OSError(errno.ENOSPC, "No space left on device")
            return real(path, data)

        monkeypatch.setattr(writer.Path, "write_bytes", failing)
        where = r"\.001001\.tmp/depth/000007\.png"
    with pytest.raises(GenerationError, match=f"disk full while writing .*{where}.* free: .*--resume"):
        generate(cfg, out=root, progress=False)
    monkeypatch.undo()
    assert _finished_scenes_match(ref, root) == 1
    # image 17 failed: shards 0-4 and 5-9 made scene 1000, shard 10-14 is done in scene 1001, shard 15-19 is not
    tmp = root / "train_render" / ".001001.tmp"
    assert sorted(p.name for p in tmp.glob(".done_*.json")) == [".done_000010.json"]
    s = generate(cfg, out=root, resume=True, progress=False)
    assert s["already_done"] == 15
    assert_same_dataset(ref, root)


def test_objects_subset_then_resume_completes_the_same_dataset(reference, work):
    ref, cfg, _ = reference
    root = work / "subset"
    s = generate(cfg, out=root, objects=[2], progress=False)
    assert sorted(p.name for p in (root / "train_render").iterdir()) == ["002000", "002001"]   # 2*1000 + i//10
    assert s["images"]["train_render"] == 20 and s["images"]["test"] == 40
    if HAVE_FUSE:
        assert "train_fuse" not in s["images"] and "object(s) [1]" in s["skipped"]["train_fuse"]
    s = generate(cfg, out=root, resume=True, progress=False)
    assert s["images"].get("train_render") == 20 and "test" not in s["images"]
    assert_same_dataset(ref, root)


def test_resume_with_other_config_names_the_keys(reference, work):
    ref, _, _ = reference
    before = {k: p.stat().st_mtime_ns for k, p in files(ref).items()}
    p = pipeline(work, "other.yaml", seed=6, poses={"distance_mm": [600.0, 900.0]})
    r = _cli("generate", p, "--out", ref, "--resume", "--workers", "2")
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "--resume refused" in lines[0] and "keys that differ: poses.distance_mm, seed" in lines[0]
    assert {k: p.stat().st_mtime_ns for k, p in files(ref).items()} == before


def test_unreachable_dask_scheduler_fails_fast_with_one_line(work):
    pytest.importorskip("distributed")
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()                                   # nothing listens there now
    p = pipeline(work, "nosched.yaml", backend="dask")
    env = dict(os.environ, **{ENV_TIMEOUT: "3"})
    t0 = time.monotonic()
    r = _cli("generate", p, "--out", work / "nosched", "--scheduler", f"tcp://127.0.0.1:{port}", env=env,
             timeout=120)
    elapsed = time.monotonic() - t0
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert f"dask scheduler tcp://127.0.0.1:{port} did not answer within 3 s" in lines[0]
    assert elapsed < 30
    assert not list((work / "nosched").rglob("*.jpg")) and not (work / "nosched" / RUN_FILE).exists()


def test_connect_timeout_setting(monkeypatch):
    monkeypatch.delenv(ENV_TIMEOUT, raising=False)
    assert connect_timeout() == DEFAULT_TIMEOUT_S <= 20
    assert connect_timeout(2.5) == 2.5
    monkeypatch.setenv(ENV_TIMEOUT, "7")
    assert connect_timeout() == 7.0
    monkeypatch.setenv(ENV_TIMEOUT, "soon")
    with pytest.raises(ClusterError, match="DATAGEN_DASK_TIMEOUT_S='soon'"):
        connect_timeout()
    with pytest.raises(ClusterError, match="positive"):
        connect_timeout(0)
