"""What a test needs from this machine, and what happens without it: a skip that says why, except under
``CI=true``, where CI has installed everything (``.ci/setup-system.sh``) and a missing piece fails the run."""

from __future__ import annotations

import os
from pathlib import Path
from typing import NoReturn

import pytest

REPO = Path(__file__).resolve().parents[2]
#: reference material beside the repository (in CI and for every developer): the full OpenDLV message set,
#: the OpenDLV microservice sources; never copied into the repository (their licences are not ours)
SHARED = REPO.parent / "shared"
CHROMIUM = Path("/usr/bin/chromium")


def in_ci() -> bool:
    return os.environ.get("CI") == "true"


def skip_or_fail(reason: str) -> NoReturn:
    """Skip with ``reason``; under CI=true, fail with it instead."""
    if in_ci():
        pytest.fail(f"CI=true requires this: {reason}")
    pytest.skip(reason)


def shared_file(name: str) -> Path:
    """A file of ../shared/ beside the repository (skip_or_fail without it)."""
    path = SHARED / name
    if not path.exists():
        skip_or_fail(f"{name} is not in {SHARED} (the shared reference material beside the repository)")
    return path


def require_chromium() -> Path:
    if not CHROMIUM.exists():
        skip_or_fail(f"headless Chromium ({CHROMIUM}) is not installed (.ci/setup-system.sh installs it)")
    return CHROMIUM


def require_netns() -> None:
    from tests.support.netns import netns_available

    ok, why = netns_available()
    if not ok:
        skip_or_fail(
            f"no private network namespace here ({why}); multicast that cannot pin 127.0.0.1 must not "
            "run on the host network"
        )


def require_opendlv_gps_nmea() -> Path:
    """The real OpenDLV GNSS proxy, built from ../shared/opendlv/ by scripts/build-opendlv-gps-nmea (cached)."""
    from tools.opendlv import OpendlvUnavailable, build_gps_nmea

    try:
        return build_gps_nmea()
    except OpendlvUnavailable as exc:
        if exc.code in (2, 3):  # no source tarball / no cmake, g++ or make
            skip_or_fail(str(exc))
        raise AssertionError(str(exc)) from exc
