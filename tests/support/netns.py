"""Run a command inside a private network namespace, so multicast that does not pin an interface stays here.

Used for peers that cannot pin 127.0.0.1 (pycluon's OD4Session, python-can's udp_multicast): inside
``unshare -n`` only a loopback device exists, with a multicast route, so nothing can leave the host.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Sequence

NETNS_SETUP = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"


def netns_available() -> tuple[bool, str]:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return False, "unshare or ip (iproute2) is not installed"
    r = subprocess.run(["unshare", "-n", "sh", "-c", NETNS_SETUP], capture_output=True, text=True)
    if r.returncode != 0:
        return False, f"cannot create a private network namespace here: {r.stderr.strip()}"
    return True, ""


def run_in_netns(
    cmd: Sequence[str], *, timeout: float = 60.0, env: dict[str, str] | None = None, cwd: str | None = None
) -> subprocess.CompletedProcess[str]:
    """Run ``cmd`` in a new network namespace with loopback multicast; returns the completed process."""
    script = NETNS_SETUP + ' && exec "$@"'
    full_env = dict(os.environ)
    full_env.update(env or {})
    return subprocess.run(
        ["unshare", "-n", "sh", "-c", script, "sh", *cmd],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=full_env,
        cwd=cwd,
    )
