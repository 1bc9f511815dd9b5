"""This host only, for the tools that start local processes (the demo, tests, benchmarks): ports on loopback,
and private network namespaces for programs whose multicast cannot be pinned to 127.0.0.1.

Inside ``unshare -n`` only a loopback device exists, brought up with multicast and a route for 224.0.0.0/4,
so a program that joins or sends on "the default interface" (libcluon's OD4Session, python-can's
udp_multicast) reaches the others inside, and nothing leaves the host.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
from collections.abc import Sequence

__all__ = [
    "NETNS_SETUP",
    "free_port",
    "in_private_netns",
    "net_devices",
    "netns_argv",
    "netns_available",
    "netns_id",
    "port_free",
]

#: what a new network namespace needs before its loopback carries multicast
NETNS_SETUP = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now (the kernel's pick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def port_free(port: int) -> bool:
    """True if TCP ``port`` on 127.0.0.1 can be bound now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def net_devices(proc_net_dev: str = "/proc/self/net/dev") -> list[str]:
    """This process's network namespace's devices (``/proc/self/net/dev`` follows the namespace; a sysfs
    mounted outside it, ``/sys/class/net``, does not)."""
    with open(proc_net_dev, encoding="ascii") as fh:
        return [line.split(":", 1)[0].strip() for line in fh.readlines()[2:] if ":" in line]


def netns_id() -> int:
    """This process's network namespace (the inode of ``/proc/self/ns/net``): another one has another id."""
    return os.stat("/proc/self/ns/net").st_ino


def in_private_netns() -> bool:
    """True if loopback is this network namespace's only device (nothing sent here can leave the host)."""
    try:
        return net_devices() == ["lo"]
    except OSError:
        return False


def netns_argv(cmd: Sequence[str]) -> list[str]:
    """``cmd`` run in a new network namespace whose loopback carries multicast (see the module doc)."""
    return ["unshare", "-n", "sh", "-c", NETNS_SETUP + ' && exec "$@"', "sh", *cmd]


def netns_available() -> tuple[bool, str]:
    """Whether this process may create one (root or CAP_SYS_ADMIN, iproute2), and why not."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return False, "unshare or ip (iproute2) is not installed"
    r = subprocess.run(["unshare", "-n", "sh", "-c", NETNS_SETUP], capture_output=True, text=True)
    if r.returncode != 0:
        return False, f"cannot create a private network namespace here: {r.stderr.strip()}"
    return True, ""
