"""Run ownership of a dataset folder: a run owns the folder through ``.datagen_run.json`` (run id, pid, host).

Workers check it before every image and before a shard's marker: a worker orphaned by a killed parent (loky
workers go on with their queue) stops as soon as a later run takes the folder over, so it cannot write into a
scene the new run finalises. A run refuses a folder whose owner is alive on this host.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import time
import uuid
from pathlib import Path

from ..errors import DatagenError
from . import format as bop

__all__ = ["GenerationError", "RUN_FILE", "io_error", "refuse_if_in_use", "claim_run", "release_run", "check_owner"]

log = logging.getLogger(__name__)

RUN_FILE = ".datagen_run.json"


class GenerationError(DatagenError, RuntimeError):
    """Generation cannot go on (disk full, output folder in use, incompatible resume); one-line message."""


def io_error(exc: OSError, what: str = "write") -> GenerationError:
    """A GenerationError naming the file of an OSError that is not a full disk (read-only, permissions, a
    file where a folder must be, ...)."""
    where = exc.filename or "the output folder"
    return GenerationError(f"cannot {what} {where}: {exc.strerror or exc}")


def _read_run(root: Path) -> dict | None:
    """The run file's record, or None when there is none or it is not a run's (unreadable, cut short, or
    JSON that is not a mapping): no owner."""
    try:
        rec = json.loads((Path(root) / RUN_FILE).read_text())
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:                                   # a killed process not yet reaped by its parent is a zombie
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def refuse_if_in_use(root: Path) -> None:
    """GenerationError while the run that owns ``root`` is alive on this host."""
    old = _read_run(root)
    if old and old.get("host") == socket.gethostname() and isinstance(old.get("pid"), int) \
            and old["pid"] != os.getpid() and _pid_alive(old["pid"]):
        raise GenerationError(f"{root}: output folder in use by another datagen run (pid {old['pid']}); "
                              f"wait for it, or delete {Path(root) / RUN_FILE} if that run is gone")


def claim_run(root: Path) -> str:
    """Take the folder over for this run (a run of another host is taken over with a warning)."""
    refuse_if_in_use(root)
    old = _read_run(root)
    host = socket.gethostname()
    if old and old.get("host") != host:
        log.warning("%s: taking over from a run on host %s (pid %s); make sure it has stopped", root,
                    old.get("host"), old.get("pid"))
    run_id = uuid.uuid4().hex
    bop.write_json_atomic(Path(root) / RUN_FILE, {"run_id": run_id, "pid": os.getpid(), "host": host,
                                                  "started": time.time()})
    return run_id


def release_run(root: Path, run_id: str) -> None:
    old = _read_run(root)
    if old and old.get("run_id") == run_id:
        with contextlib.suppress(FileNotFoundError):
            (Path(root) / RUN_FILE).unlink()


def check_owner(root: Path, run_id: str | None) -> None:
    """Stop a shard whose run no longer owns the folder; end a worker process whose run's main process, on
    this host, is gone (killed with -9: nothing would ever collect the worker's results)."""
    if run_id is None:
        return
    cur = _read_run(root)
    if cur and cur.get("run_id") == run_id and cur.get("host") == socket.gethostname() \
            and isinstance(cur.get("pid"), int) and cur["pid"] != os.getpid() and not _pid_alive(cur["pid"]):
        log.warning("%s: the run's main process (pid %d) is gone; worker %d stops", root, cur["pid"], os.getpid())
        os._exit(1)
    if not cur or cur.get("run_id") != run_id:
        raise GenerationError(f"{root}: the output folder was taken over by another run "
                              f"(pid {cur.get('pid') if cur else '?'}); this run's shard stops")
