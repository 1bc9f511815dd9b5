"""Runs the cases that need python-can's ``udp_multicast`` inside a private network namespace.

``udp_multicast`` joins and sends on the default route and cannot pin an interface, so on this host it may
only run under ``unshare -n`` (only a loopback device, with a multicast route).  This test re-runs
pytest on the files that hold such cases inside such a namespace with ``CIC_DEVICES_NETNS=1``: there the
device plugin (tests/support/devices.py) collects only the ``udp_multicast`` back-end cases and the tests
that ask for the ``in_netns`` fixture (the closed loop).  They must all pass, and at least the expected
number must have run.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

from tests.support.devices import IN_NETNS
from tests.support.netns import run_in_netns
from tests.support.require import require_netns

REPO = Path(__file__).resolve().parents[2]
MIN_CASES = 10  # udp_multicast back-to-back cases plus the closed loop
#: the files with cases that need the namespace (the CAN back-to-back suite over udp_multicast, the closed loop)
NETNS_FILES = ("tests/services/common/canbus/test_port.py", "tests/services/vehicle_sim/test_closed_loop.py")


@pytest.mark.skipif(IN_NETNS, reason="this is the wrapper; it does not run inside the namespace itself")
def test_udp_multicast_cases_in_a_private_network_namespace() -> None:
    require_netns()
    r = run_in_netns(
        [
            sys.executable,
            "-m",
            "pytest",
            *NETNS_FILES,
            "-q",
            "-m",
            "not vcan",
            "-p",
            "no:cacheprovider",
            "-o",
            "addopts=",
            "-rfE",
        ],
        env={"CIC_DEVICES_NETNS": "1"},
        cwd=str(REPO),
        timeout=240,
    )
    tail = (r.stdout + r.stderr)[-6000:]
    assert r.returncode == 0, tail
    m = re.search(r"(\d+) passed", r.stdout)
    assert m and int(m.group(1)) >= MIN_CASES, tail
    assert " failed" not in r.stdout, tail
