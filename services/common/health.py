"""Health records: a service writes one about every second; ``cic health`` (the docker HEALTHCHECK) reads it.

This module imports only the standard library, so the probe that every container runs every few seconds
starts in a few tens of milliseconds.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

__all__ = ["check_health", "default_health_file", "health_main"]


def default_health_file(service: str) -> Path:
    return Path(os.environ.get("CIC_HEALTH_FILE") or Path(tempfile.gettempdir()) / f"cic-health-{service}.json")


def check_health(path: Path, max_age: float = 5.0) -> tuple[bool, str]:
    """(healthy, why): the record must exist, be at most ``max_age`` s old and say ``ok``."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        return False, f"no health record at {path}: {exc}"
    age = time.time() - float(doc.get("ts", 0))
    if age > max_age:
        return False, f"{doc.get('service')}: health record is {age:.1f} s old"
    if not doc.get("ok"):
        return False, f"{doc.get('service')}: {doc.get('detail')}"
    return True, f"{doc.get('service')}: ok ({doc.get('detail')})"


def health_main(argv: Sequence[str] | None = None) -> int:
    """``cic health [--file F] [--max-age S]``: exit 0 if the service's health record is fresh and ok."""
    p = argparse.ArgumentParser(prog="cic health", description="health probe for a docker HEALTHCHECK")
    p.add_argument("--file", default=None, help="health record (default: $CIC_HEALTH_FILE)")
    p.add_argument("--service", default=None, help="service name, to find its default health file")
    p.add_argument("--max-age", "--max_age", type=float, default=5.0)
    args = p.parse_args(list(argv or []))
    path = Path(args.file) if args.file else default_health_file(args.service or "service")
    ok, why = check_health(path, args.max_age)
    print(why)
    return 0 if ok else 1
