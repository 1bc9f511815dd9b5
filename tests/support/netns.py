"""Run a command inside a private network namespace, so multicast that does not pin an interface stays here.

Used for peers that cannot pin 127.0.0.1 (pycluon's OD4Session, python-can's udp_multicast); the namespace
itself is :func:`tools.net.netns_argv`'s.
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Sequence

from tools.net import NETNS_SETUP, netns_argv, netns_available

__all__ = ["NETNS_SETUP", "netns_available", "run_in_netns"]


def run_in_netns(
    cmd: Sequence[str], *, timeout: float = 60.0, env: dict[str, str] | None = None, cwd: str | None = None
) -> subprocess.CompletedProcess[str]:
    """Run ``cmd`` in a new network namespace with loopback multicast; returns the completed process."""
    full_env = dict(os.environ)
    full_env.update(env or {})
    return subprocess.run(netns_argv(cmd), capture_output=True, text=True, timeout=timeout, env=full_env, cwd=cwd)
