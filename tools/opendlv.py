"""The real OpenDLV GNSS proxy, opendlv-device-gps-nmea: where its program is, building it if needed.

Its source is test material beside the checkout (``../shared/opendlv/``, GPL-3.0; this project is
Apache-2.0): ``scripts/build-opendlv-gps-nmea`` extracts and builds it under ``.ci-cache/`` (cached by the
tarball's hash) and prints the program's path.  The demo (``cic demo --gnss opendlv-device-gps-nmea``) and
the tests that run it find it here.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

__all__ = ["BUILD_SCRIPT", "PROGRAM", "OpendlvUnavailable", "build_gps_nmea", "find_gps_nmea"]

PROGRAM = "opendlv-device-gps-nmea"
BUILD_SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "build-opendlv-gps-nmea"
BUILD_TIMEOUT_S = 900.0


class OpendlvUnavailable(Exception):
    """The program cannot be had here.  ``code``: the build script's exit code (2: no source tarball, 3: no
    cmake, g++ or make, 1: the build failed), or 0 for anything else."""

    def __init__(self, message: str, code: int = 0) -> None:
        super().__init__(message)
        self.code = code


def build_gps_nmea() -> Path:
    """The program built from the source beside the checkout (or the cached build)."""
    if not BUILD_SCRIPT.exists():
        raise OpendlvUnavailable(f"{PROGRAM} is not on PATH and this is no checkout ({BUILD_SCRIPT} is missing)")
    try:
        r = subprocess.run([str(BUILD_SCRIPT)], capture_output=True, text=True, timeout=BUILD_TIMEOUT_S)
    except subprocess.TimeoutExpired as exc:
        raise OpendlvUnavailable(f"building {PROGRAM} took over {BUILD_TIMEOUT_S:.0f} s") from exc
    if r.returncode != 0:
        why = (r.stderr.strip().splitlines() or [f"exit code {r.returncode}"])[-1]
        raise OpendlvUnavailable(f"cannot build {PROGRAM}: {why}", r.returncode)
    lines = r.stdout.strip().splitlines()
    path = Path(lines[-1]) if lines else None
    if path is None or not (path.is_file() and os.access(path, os.X_OK)):
        raise OpendlvUnavailable(f"{BUILD_SCRIPT.name} printed no program: {r.stdout.strip()!r}")
    return path


def find_gps_nmea(given: Path | None = None) -> Path:
    """``given`` (it must be an executable file), else the program on PATH, else :func:`build_gps_nmea`."""
    if given is not None:
        if not (given.is_file() and os.access(given, os.X_OK)):
            raise OpendlvUnavailable(f"{given}: not an executable file")
        return given.resolve()
    found = shutil.which(PROGRAM)
    return Path(found) if found else build_gps_nmea()
