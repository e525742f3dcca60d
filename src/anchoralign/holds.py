"""Hold files: which live process on this machine is running a grid job, collecting the demos or computing a
head warm-up.

Why: a grid (`train.py -m +sweep=paper`) on a machine with cores to spare runs faster as two (or more)
copies of the same command. Each copy skips the jobs another copy holds (`skip_if_done` runs only,
training/train_policy.py); a copy whose demos another copy is collecting waits for them
(data/datamodule.py), and one whose warm-up another copy is computing waits for that warm-up's store
entry (training/warm_start.py), instead of doing either again (`hold_unless`). Without holds both copies
would train the same job into the same directory, both would collect the demos into one folder, and both
would pay for the shared warm-up. It sits below every floor (like paths.py) because the data floor and
the training floor both take holds.

A hold is a small JSON file (host, pid, the process's start time) created with O_EXCL. It counts only
while its process lives on this host: a hold left by a killed process, by a reused pid (the start
time differs) or by another host is stale, and the next taker replaces it. Other hosts are not
checked on purpose: a SLURM array's tasks never share a run directory, and a requeued task must be
able to take its own directory back.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import time
from pathlib import Path
from typing import Any, Callable

log = logging.getLogger(__name__)


def _start_ticks(pid: int) -> str | None:
    """The process's start time (clock ticks since boot, /proc/<pid>/stat field 22); None off Linux."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat[stat.rindex(")") + 2:].split()[19]


def me() -> dict[str, Any]:
    return {"host": socket.gethostname(), "pid": os.getpid(), "start": _start_ticks(os.getpid()),
            "since": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def alive(rec: dict[str, Any]) -> bool:
    """Whether the process a hold names still runs (on this host, the same process, not this one)."""
    if rec.get("host") != socket.gethostname():
        return False
    pid = int(rec.get("pid", -1))
    if pid <= 0 or pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, owned by another user
        pass
    start = _start_ticks(pid)
    return start is None or rec.get("start") in (None, start)


def read(path: str | Path) -> dict[str, Any] | None:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def acquire(path: str | Path) -> dict[str, Any] | None:
    """Take the hold at `path`: None when this process now holds it, else the live holder's record."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(3):  # a stale hold is replaced; two takers race on the O_EXCL create
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            rec = read(path)
            if rec is not None and alive(rec):
                return rec
            if rec is not None and rec.get("host") == socket.gethostname() and int(rec.get("pid", -1)) == os.getpid():
                return None  # this process holds it already
            try:
                path.unlink()
            except FileNotFoundError:
                pass
            continue
        with os.fdopen(fd, "w") as f:
            json.dump(me(), f)
        return None
    rec = read(path)
    return rec if rec is not None and alive(rec) else None


def release(path: str | Path) -> None:
    """Drop the hold if this process holds it."""
    path = Path(path)
    rec = read(path)
    if rec is not None and rec.get("host") == socket.gethostname() and int(rec.get("pid", -1)) == os.getpid():
        try:
            path.unlink()
        except FileNotFoundError:
            pass


def describe(rec: dict[str, Any]) -> str:
    return f"pid {rec.get('pid')} on {rec.get('host')} (since {rec.get('since')})"


def hold_unless(path: str | Path, ready: Callable[[], bool], what: str, poll_s: float = 15.0) -> bool:
    """Take the hold at `path` to do a piece of work once on this machine, unless it is done.

    True: this process holds it and does the work now (then `release(path)`). False: `ready()` is true,
    because the work was finished before this process took the hold, or by the live process that held it,
    which is waited for (`ready()` checked every `poll_s` s). A holder that dies leaves a stale hold, and the
    next check takes it over."""
    told = False
    while True:
        holder = acquire(path)
        if holder is None:
            if ready():  # finished between the caller's look and this hold
                release(path)
                return False
            return True
        if not told:
            log.info("%s is %s; waiting for it (checked every %.0f s)", describe(holder), what, poll_s)
            told = True
        time.sleep(poll_s)
        if ready():
            return False
