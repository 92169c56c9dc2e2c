"""datagen.bop.runlock: a run owns its dataset folder through ``.datagen_run.json`` (run id, pid, host); a folder
whose owner is alive on this host is refused, a dead owner's folder is taken over, and a shard or worker of a
run that no longer owns the folder stops (docs/design.md, "Dataset layout": a run owns its output folder
through its run file)."""
import errno
import json
import logging
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from datagen.bop.runlock import (
    RUN_FILE,
    GenerationError,
    check_owner,
    claim_run,
    io_error,
    refuse_if_in_use,
    release_run,
)

ROOT = Path(__file__).resolve().parents[1]


def _write_run(folder: Path, **entry) -> None:
    (folder / RUN_FILE).write_text(json.dumps(entry))


def _read_run(folder: Path) -> dict:
    return json.loads((folder / RUN_FILE).read_text())


def _sleeper() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])


def _state(pid: int) -> str:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]


def test_the_run_file_name_and_what_claim_writes(tmp_path):
    assert RUN_FILE == ".datagen_run.json"
    t0 = time.time()
    run_id = claim_run(tmp_path)
    entry = _read_run(tmp_path)
    assert entry["run_id"] == run_id and len(run_id) == 32 and int(run_id, 16) >= 0
    assert entry["pid"] == os.getpid() and entry["host"] == socket.gethostname()
    assert t0 - 1 <= entry["started"] <= time.time() + 1
    assert not list(tmp_path.glob("*.tmp"))
    # the same process may claim again (a run restarted in-process): a new run id replaces the old one
    again = claim_run(tmp_path)
    assert again != run_id and _read_run(tmp_path)["run_id"] == again


def test_release_removes_only_this_runs_file(tmp_path):
    run_id = claim_run(tmp_path)
    release_run(tmp_path, "someone-else")
    assert _read_run(tmp_path)["run_id"] == run_id
    release_run(tmp_path, run_id)
    assert not (tmp_path / RUN_FILE).exists()
    release_run(tmp_path, run_id)                  # already gone: nothing to do, no error


def test_a_live_owner_on_this_host_is_refused_and_a_dead_one_is_not(tmp_path):
    proc = _sleeper()
    try:
        _write_run(tmp_path, run_id="a" * 32, pid=proc.pid, host=socket.gethostname(), started=0.0)
        with pytest.raises(GenerationError) as e:
            refuse_if_in_use(tmp_path)
        msg = str(e.value)
        assert f"pid {proc.pid}" in msg and str(tmp_path / RUN_FILE) in msg and "\n" not in msg
        with pytest.raises(GenerationError):
            claim_run(tmp_path)
        assert _read_run(tmp_path)["pid"] == proc.pid            # the refused claim changed nothing
        proc.kill()
        deadline = time.time() + 10                               # killed, not yet reaped: a zombie
        while _state(proc.pid) != "Z" and time.time() < deadline:
            time.sleep(0.01)
        assert _state(proc.pid) == "Z"
        refuse_if_in_use(tmp_path)
    finally:
        proc.kill()
        proc.wait()
    refuse_if_in_use(tmp_path)                                    # reaped: no such process
    run_id = claim_run(tmp_path)
    assert _read_run(tmp_path) | {"started": 0} == {"run_id": run_id, "pid": os.getpid(),
                                                    "host": socket.gethostname(), "started": 0}


def test_an_owner_on_another_host_is_taken_over_with_a_warning(tmp_path, caplog):
    # a live pid here, but the run file says another host: its pid says nothing about this host's processes
    _write_run(tmp_path, run_id="b" * 32, pid=os.getppid(), host="some-other-host", started=0.0)
    refuse_if_in_use(tmp_path)
    with caplog.at_level(logging.WARNING, logger="datagen.bop.runlock"):
        run_id = claim_run(tmp_path)
    assert any("some-other-host" in r.getMessage() and "taking over" in r.getMessage() for r in caplog.records)
    assert _read_run(tmp_path)["run_id"] == run_id


@pytest.mark.parametrize("content", ["", "{not json", '{"run_id": "x"', "[1, 2]", '"x"'])
def test_an_unreadable_run_file_is_no_owner(tmp_path, content):
    (tmp_path / RUN_FILE).write_text(content)          # e.g. cut short by a full disk
    refuse_if_in_use(tmp_path)
    with pytest.raises(GenerationError, match=r"taken over by another run \(pid \?\)"):
        check_owner(tmp_path, "c" * 32)
    run_id = claim_run(tmp_path)
    assert _read_run(tmp_path)["run_id"] == run_id


def test_check_owner(tmp_path):
    check_owner(tmp_path, None)                         # a run without a run id (no folder claimed) never stops
    run_id = claim_run(tmp_path)
    check_owner(tmp_path, run_id)                       # this process owns it
    later = claim_run(tmp_path)                         # another run takes the folder over
    with pytest.raises(GenerationError) as e:
        check_owner(tmp_path, run_id)
    assert "taken over by another run" in str(e.value) and f"pid {os.getpid()}" in str(e.value)
    check_owner(tmp_path, later)
    (tmp_path / RUN_FILE).unlink()                      # the run file is gone: the folder is no longer ours
    with pytest.raises(GenerationError, match=r"pid \?"):
        check_owner(tmp_path, later)


_ORPHAN = """
import json, sys
from pathlib import Path
from datagen.bop.runlock import RUN_FILE, check_owner
folder, pid, host, run_id = Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
(folder / RUN_FILE).write_text(json.dumps({"run_id": run_id, "pid": pid, "host": host, "started": 0}))
check_owner(folder, run_id)
print("went on")
"""


def _orphan(folder: Path, pid: int, host: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-c", _ORPHAN, str(folder), str(pid), host, "d" * 32], env=env,
                          capture_output=True, text=True, timeout=60)


def test_a_worker_whose_main_process_died_exits_and_one_whose_main_lives_goes_on(tmp_path):
    dead = _sleeper()
    dead.kill()
    dead.wait()
    r = _orphan(tmp_path, dead.pid, socket.gethostname())
    assert r.returncode == 1 and "went on" not in r.stdout
    assert f"pid {dead.pid}" in r.stderr and "is gone" in r.stderr
    r = _orphan(tmp_path, os.getpid(), socket.gethostname())          # the main process (this one) lives
    assert r.returncode == 0 and "went on" in r.stdout, r.stderr[-2000:]
    r = _orphan(tmp_path, dead.pid, "some-other-host")                # pids of another host are not checked
    assert r.returncode == 0 and "went on" in r.stdout, r.stderr[-2000:]


def test_io_error_names_the_file_and_the_reason():
    e = io_error(OSError(errno.EROFS, "Read-only file system", "/data/out/camera.json"))
    assert isinstance(e, GenerationError) and isinstance(e, RuntimeError)
    assert str(e) == "cannot write /data/out/camera.json: Read-only file system"
    assert str(io_error(OSError(errno.EACCES, "Permission denied"), "read")) == \
        "cannot read the output folder: Permission denied"
