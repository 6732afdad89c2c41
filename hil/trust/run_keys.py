"""The run's secret: what attributes the run's own messages without TLS (docs/protocol.md,
"Message authentication").

At the start of every run the launcher draws a random secret (:mod:`secrets`). Each service
gets it in its environment (``HIL_RUN_KEY``, never in ``OUT/config/*.json``, which tools read),
derives every sender's MAC key from it, signs what it puts and checks what it receives. Tools
(``hil fault``) and external devices get only their own sender key, in a 0600 file of the run's
private folder (0700, outside ``OUT`` like a secure run's ephemeral keys: under
``$XDG_RUNTIME_DIR`` when that is this user's own), which ``OUT/run.json`` points to; the
folder is removed when the run ends, cut short or not, so the keys of a finished run are gone
with it.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import stat
import tempfile
from collections.abc import Iterable
from pathlib import Path

from shared.security import (
    RUN_KEY_ENV,
    RUN_UNSIGNED_ENV,
    TOOL,
    RunAuth,
    sender_key,
)

SECRET_BYTES = 32
"""Length of a run's secret (256 bits, the HMAC-SHA256 key size)."""


class RunSecret:
    """One run's secret and its private folder (see the module docstring).

    Parameters
    ----------
    external : iterable of str
        The services replaced by devices: their messages may come without a MAC (counted as
        unauthenticated), and each gets a key file it may use instead.
    """

    def __init__(self, external: Iterable[str]) -> None:
        self._secret = secrets.token_bytes(SECRET_BYTES)
        self.external = tuple(external)
        self.private = private_run_folder()

    def auth(self) -> RunAuth:
        """The launcher's keys: it signs as the harness and checks everyone."""
        return RunAuth(secret=self._secret, unsigned=frozenset(self.external))

    def child_env(self) -> dict[str, str]:
        """The environment entries that give a service process the run's keys."""
        return {RUN_KEY_ENV: self._secret.hex(), RUN_UNSIGNED_ENV: ",".join(self.external)}

    def write_key(self, sender: str) -> Path:
        """Write ``sender``'s own key (``SENDER HEXKEY``) to a 0600 file of the private folder
        and return its path."""
        path = self.private / f"{sender}.key"
        line = f"{sender} {sender_key(self._secret, sender).hex()}\n"
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w", encoding="ascii") as f:
            f.write(line)
        return path

    def run_json(self) -> dict[str, object]:
        """What ``OUT/run.json`` says about the keys: the tools' key file and each external
        device's (paths only, never a key)."""
        keys = {name: str(self.write_key(name).resolve()) for name in self.external}
        return {"run_keys": {"tool": str(self.write_key(TOOL).resolve()), "external": keys}}

    def close(self) -> None:
        """Remove the private folder (the run is over: its keys are worthless and go)."""
        with contextlib.suppress(OSError):
            shutil.rmtree(self.private)


def private_run_folder() -> Path:
    """A new, empty 0700 folder for a run's key files, away from the run's results: under
    ``$XDG_RUNTIME_DIR`` (a per-user tmpfs) when it is a folder of this user that others
    cannot enter, else in the system's temporary folder (as
    :func:`hil.trust.keys.private_folder` does for a secure run's keys, without loading the
    certificate machinery every run)."""
    base = os.environ.get("XDG_RUNTIME_DIR", "")
    parent: str | None = None
    if base:
        with contextlib.suppress(OSError):
            st = os.stat(base)
            mine = st.st_uid == os.getuid() and not st.st_mode & 0o077
            if stat.S_ISDIR(st.st_mode) and mine:
                parent = base
    path = Path(tempfile.mkdtemp(prefix="hil-run-", dir=parent))
    os.chmod(path, 0o700)  # mkdtemp's 0700 already; said here, not assumed
    return path
