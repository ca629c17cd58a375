"""One campaign per folder at a time (``FolderLock``)."""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

from hil.errors import ConfigError


class FolderLock:
    """One campaign per folder at a time: an exclusive lock on DIR/.campaign.lock for as
    long as the campaign runs, and in the file who holds it (pid, start time, campaign), so
    a second one is refused with the owner named. The lock is the kernel's (flock), so a
    campaign killed with kill -9 releases it."""

    def __init__(self, folder: Path, name: str):
        import fcntl
        self.path = folder / ".campaign.lock"
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                owner = json.loads(os.pread(self.fd, 4096, 0) or b"{}")
            except (OSError, ValueError):
                owner = {}
            os.close(self.fd)
            raise ConfigError(f"{folder}: in use by campaign '{owner.get('campaign', '?')}' (pid {owner.get('pid', '?')}, "
                              f"started {owner.get('started', '?')}); expected a folder no other campaign is "
                              "running in") from None
        os.ftruncate(self.fd, 0)
        os.pwrite(self.fd, json.dumps({"campaign": name, "pid": os.getpid(),
                                       "started": time.strftime("%Y-%m-%d %H:%M:%S")}).encode(), 0)

    def release(self) -> None:
        try:
            os.close(self.fd)
        except OSError:
            pass
