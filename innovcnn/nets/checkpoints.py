"""Training runs on disk: the run folder of a model and object, checkpoints (written atomically, loaded with
``torch.load(weights_only=True)``), the nets they hold, and what makes a finished run reusable (its settings,
run-neutral keys aside, and the digest of its data).

Run layout: ``RUN/<model>/obj_XXXXXX/{checkpoint.pt, metrics.jsonl, config.yaml}``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import fcntl
import hashlib
import io
import json
import os
import pickle
import warnings
from pathlib import Path

import torch
import yaml

from datagen.bop.files import atomic_write_bytes
from datagen.config.content import lasting_content_settings
from datagen.config.pipeline import content_settings

from ..config import InnovTrainConfig, PVNetTrainConfig
from ..errors import TrainError
from .innovation import InnovationCNN
from .pvnet import PVNet

__all__ = ["CKPT_VERSION", "RUN_NEUTRAL_KEYS", "config_differences", "data_digest", "data_matches", "file_digest",
           "resolve_device", "run_dir", "run_lock", "save_checkpoint", "load_checkpoint", "build_model",
           "model_from_checkpoint"]


CKPT_VERSION = 1

# settings that do not change the trained model: where it runs, how it is logged and validated
RUN_NEUTRAL_KEYS = frozenset({"num_workers", "device", "log_every", "val_every", "val_every_steps", "val_images",
                              "val_pose", "objects", "num_threads", "compile", "prefetch"})


def config_differences(old: dict, new: dict) -> list[str]:
    """Dotted keys whose values differ between two ``to_dict`` training configs (run-neutral keys aside)."""
    out = []
    for k in sorted(set(old) | set(new)):
        if k in RUN_NEUTRAL_KEYS:
            continue
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += [f"{k}.{d}" for d in config_differences(a, b)]
        elif a != b:
            out.append(f"{k} {a!r} -> {b!r}")
    return out


def _dataset_meta(root: str | Path) -> dict | None:
    """A dataset's ``dataset.yaml`` as a mapping; None without one (or one that cannot be read)."""
    try:
        meta = yaml.safe_load((Path(root) / "dataset.yaml").read_text())
    except (OSError, yaml.YAMLError):
        return None
    return meta if isinstance(meta, dict) else None


def _digest(meta: dict, legacy: bool) -> str:
    import hashlib
    config = meta.get("config")
    config = config if isinstance(config, dict) else {}
    conf = content_settings(config) if legacy else lasting_content_settings(config)
    key = {"config": conf, "seed": meta.get("seed"), "inputs": meta.get("inputs")}
    return hashlib.sha1(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()


def data_digest(root: str | Path, legacy: bool = False) -> str | None:
    """sha1 of what defines a datagen dataset's content in its ``dataset.yaml``: the resolved config's lasting
    content settings (:func:`datagen.config.content.lasting_content_settings`: less the output-neutral keys,
    :data:`datagen.config.pipeline.OUTPUT_NEUTRAL_KEYS`, which a later generation with other training settings
    rewrites, and less what a newer datagen adds to the file without changing a byte), the seed and the input
    digests (not the package versions); None for a dataset without one (or one that cannot be read).
    ``legacy``: the digest earlier runs recorded (every content setting of the file as it is)."""
    meta = _dataset_meta(root)
    return None if meta is None else _digest(meta, legacy)


def data_matches(recorded: str | None, root: str | Path) -> bool:
    """Whether a run's recorded data digest is that of the dataset at ``root`` now (as :func:`data_digest`
    takes it, or as earlier runs took it); True for a run that recorded none."""
    if recorded is None:
        return True
    meta = _dataset_meta(root)
    return recorded in ((None,) if meta is None else (_digest(meta, False), _digest(meta, True)))


def resolve_device(name: str = "auto") -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise TrainError("device 'cuda' requested but torch sees no CUDA device")
    return torch.device(name)


def run_dir(out: str | Path, model: str, obj_id: int) -> Path:
    return Path(out) / model / f"obj_{obj_id:06d}"


def file_digest(path: str | Path) -> str:
    """sha1 of a file's bytes (a checkpoint's: what a later stage was made from)."""
    h = hashlib.sha1()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


LOCK_FILE = ".train.lock"
_held: dict = {}                       # run folder -> [open lock file, depth]: the lock is re-entrant in a process


@contextlib.contextmanager
def run_lock(rdir: str | Path):
    """Hold ``rdir/.train.lock`` (an exclusive ``flock``) while a run folder is trained: a second training of
    the same folder, from this host, fails at once naming the folder and the holder's pid. The kernel drops
    the lock when its process dies, so a run killed with -9 leaves no stale lock. Re-entrant within a
    process (the stage and ``train`` both take it)."""
    key = str(Path(rdir).resolve())
    if key in _held:
        _held[key][1] += 1
        try:
            yield
        finally:
            _held[key][1] -= 1
        return
    Path(rdir).mkdir(parents=True, exist_ok=True)
    fh = open(Path(rdir) / LOCK_FILE, "a+")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        fh.seek(0)
        holder = fh.read().strip() or "?"
        fh.close()
        if exc.errno in (errno.EAGAIN, errno.EACCES):
            raise TrainError(f"{rdir}: in use by another training run (pid {holder}); wait for it or choose "
                             f"another --out") from None
        raise
    fh.seek(0)
    fh.truncate()
    fh.write(str(os.getpid()))
    fh.flush()
    _held[key] = [fh, 1]
    try:
        yield
    finally:
        _held[key][1] -= 1
        if _held[key][1] == 0:
            del _held[key]
            fh.close()                 # closing the file releases the lock


# ---------------------------------------------------------------------------------------- checkpoints


def save_checkpoint(path: Path, model: torch.nn.Module, optimizer, meta: dict, scaler=None) -> None:
    """Atomic torch.save of {"model", "optimizer", "meta"} (and the AMP grad scaler's state, when there is
    one); ``meta`` holds only plain types."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    net = getattr(model, "module", model)   # the module inside a DDP wrapper
    obj = {"format": "innovcnn-checkpoint", "version": CKPT_VERSION, "model": net.state_dict(),
           "optimizer": optimizer.state_dict() if optimizer is not None else {}, "meta": meta}
    if scaler is not None:
        obj["scaler"] = scaler.state_dict()
    buf = io.BytesIO()
    torch.save(obj, buf)
    try:
        atomic_write_bytes(path, buf.getvalue())
    except OSError as exc:
        raise TrainError(f"{path}: cannot write the checkpoint ({exc.strerror or exc}); the previous one, if "
                         f"any, is kept") from None


def load_checkpoint(path: str | Path, kind: str | None = None, map_location="cpu") -> dict:
    """Load a checkpoint written by :func:`save_checkpoint` (``weights_only=True``); a missing, corrupt or
    foreign file, or one of another model kind, raises :class:`TrainError` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise TrainError(f"{path}: checkpoint not found")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            obj = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError:     # the weights-only unpickler met a global: code, not weights
        raise TrainError(f"{path}: not a checkpoint written by innovcnn (refused: unsafe pickle)") from None
    except Exception as exc:  # torch raises several types for corrupt or truncated files
        raise TrainError(f"{path}: not a loadable checkpoint ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0][:160] if str(exc) else ''})") from None
    if not isinstance(obj, dict) or obj.get("format") != "innovcnn-checkpoint" or "model" not in obj:
        raise TrainError(f"{path}: not an innovcnn checkpoint (a foreign file?)")
    got = obj.get("meta", {}).get("kind")
    if kind is not None and got != kind:
        raise TrainError(f"{path}: checkpoint of a '{got}' model, expected '{kind}'")
    return obj


def build_model(kind: str, num_keypoints: int, tc) -> torch.nn.Module:
    if kind == "pvnet":
        return PVNet(num_keypoints=num_keypoints, width=tc.net_width)
    return InnovationCNN(num_keypoints=num_keypoints, use_autoencoder=tc.autoencoder,
                         coord_channels=tc.coord_channels, width=tc.net_width)


def model_from_checkpoint(obj: dict, device: torch.device) -> torch.nn.Module:
    """Rebuild the model a checkpoint describes and load its weights (strict)."""
    meta = obj["meta"]
    cls = PVNetTrainConfig if meta["kind"] == "pvnet" else InnovTrainConfig
    fields = {f.name for f in dataclasses.fields(cls)}
    tc = cls(**{k: v for k, v in meta["train_config"].items() if k in fields and k not in ("augment", "zoom")})
    net = build_model(meta["kind"], int(meta["num_keypoints"]), tc)
    try:
        net.load_state_dict(obj["model"])
    except RuntimeError as exc:
        raise TrainError(f"checkpoint weights do not fit the model ({str(exc).splitlines()[0][:160]})") from None
    return net.to(device).eval()


# ------------------------------------------------------------------------------------------- steps
