"""The Docker engine as the deploy tools see it: a vehicle's containers, their health, their health records.

Containers of cic vehicles carry two labels, set by ``docker-compose.yml`` and the fleet compose files:
``cic.vehicle`` (the whoami) and ``cic.service`` (gnss_proxy, can_proxy, comm_5g, controller, actuation,
vehicle_sim, recorder, hermes).  Compose adds ``com.docker.compose.project``; together they name one
container.  The docker SDK (``docker`` package) is imported only when a function here needs the engine.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from docker import DockerClient
    from docker.models.containers import Container

__all__ = [
    "LABEL_PROJECT",
    "LABEL_SERVICE",
    "LABEL_VEHICLE",
    "DeployError",
    "HealthWait",
    "connect",
    "find_containers",
    "health_of",
    "read_health_record",
    "wait_healthy",
]

log = logging.getLogger(__name__)

LABEL_PROJECT = "com.docker.compose.project"
LABEL_COMPOSE_SERVICE = "com.docker.compose.service"
LABEL_SERVICE = "cic.service"
LABEL_VEHICLE = "cic.vehicle"
MAX_HEALTH_RECORD = 65536  # bytes read from a container's health record


class DeployError(RuntimeError):
    """A deploy operation cannot be done (no engine, no such container, an image missing, ...)."""


def connect(timeout: float = 30.0) -> DockerClient:
    """A client of the local engine (DOCKER_HOST etc. as the docker CLI reads them); DeployError if none."""
    try:
        import docker
        from docker.errors import DockerException
    except ImportError as exc:  # pragma: no cover - docker is a runtime dependency
        raise DeployError(f"the docker SDK is not installed: {exc}") from exc
    try:
        cl = docker.from_env(timeout=int(timeout))
        cl.ping()
    except DockerException as exc:
        raise DeployError(f"no Docker engine answers ({exc}); is dockerd running?") from exc
    return cl


def find_containers(
    cl: DockerClient,
    *,
    project: str | None = None,
    vehicle: str | None = None,
    service: str | None = None,
    include_stopped: bool = True,
) -> list[Container]:
    """cic containers, filtered by compose project, vehicle and service; sorted by vehicle, service, name."""
    labels = [LABEL_SERVICE if service is None else f"{LABEL_SERVICE}={service}"]
    if project:
        labels.append(f"{LABEL_PROJECT}={project}")
    if vehicle:
        labels.append(f"{LABEL_VEHICLE}={vehicle}")
    found = cl.containers.list(all=include_stopped, filters={"label": labels})
    return sorted(found, key=lambda c: (c.labels.get(LABEL_VEHICLE, ""), c.labels.get(LABEL_SERVICE, ""), c.name))


def health_of(attrs: dict[str, Any]) -> str:
    """``healthy``, ``unhealthy``, ``starting`` or ``none`` (no HEALTHCHECK), from inspect data."""
    state = attrs.get("State") or {}
    health = state.get("Health")
    if not health:
        return "none"
    return str(health.get("Status") or "none")


def health_detail(attrs: dict[str, Any]) -> str:
    """The output of the latest health probe (what ``cic health`` printed), one line."""
    logs = ((attrs.get("State") or {}).get("Health") or {}).get("Log") or []
    if not logs:
        return ""
    out = str(logs[-1].get("Output") or "").strip()
    return out.splitlines()[-1] if out else ""


def container_env(attrs: dict[str, Any]) -> dict[str, str]:
    out = {}
    for item in (attrs.get("Config") or {}).get("Env") or []:
        k, _, v = item.partition("=")
        out[k] = v
    return out


def read_health_record(container: Container) -> dict[str, Any] | None:
    """The service runtime's health record in a running container (None: not a cic service, or not yet)."""
    path = container_env(container.attrs).get("CIC_HEALTH_FILE")
    if not path or container.status != "running":
        return None
    try:
        res = container.exec_run(["cat", path], stdout=True, stderr=False, demux=False)
    except Exception as exc:  # the SDK raises APIError / NotFound / ConnectionError variants
        log.debug("health record of %s: %s", container.name, exc)
        return None
    if res.exit_code != 0 or not res.output:
        return None
    try:
        doc = json.loads(bytes(res.output[:MAX_HEALTH_RECORD]))
    except ValueError:
        return None
    return doc if isinstance(doc, dict) else None


@dataclass
class HealthWait:
    ok: bool
    why: str
    waited_s: float


def wait_healthy(
    cl: DockerClient,
    container_id: str,
    *,
    timeout: float,
    settle: float = 5.0,
    poll: float = 0.5,
    sleep: Callable[[float], None] = time.sleep,
) -> HealthWait:
    """Wait until a container is healthy (with a HEALTHCHECK) or has run ``settle`` s without a restart.

    Fails early when the container exits, restarts or its healthcheck reports unhealthy.
    """
    from docker.errors import NotFound

    t0 = time.monotonic()
    first_restarts: int | None = None
    running_since: float | None = None
    while True:
        waited = time.monotonic() - t0
        try:
            attrs = cl.api.inspect_container(container_id)
        except NotFound:
            return HealthWait(False, "the container is gone", waited)
        state = attrs.get("State") or {}
        restarts = int(attrs.get("RestartCount") or 0)
        if first_restarts is None:
            first_restarts = restarts
        status = str(state.get("Status"))
        if status in ("exited", "dead"):
            return HealthWait(False, f"exited with code {state.get('ExitCode')}", waited)
        if restarts > first_restarts:
            return HealthWait(False, f"restarted {restarts - first_restarts} time(s)", waited)
        health = health_of(attrs)
        if health == "healthy":
            return HealthWait(True, "healthy", waited)
        if health == "unhealthy":
            return HealthWait(False, f"unhealthy: {health_detail(attrs)}", waited)
        if health == "none" and status == "running":
            running_since = running_since if running_since is not None else time.monotonic()
            if time.monotonic() - running_since >= settle:
                return HealthWait(True, f"running {settle:g} s (no healthcheck)", waited)
        if waited >= timeout:
            return HealthWait(False, f"not healthy after {timeout:g} s (state {status}, health {health})", waited)
        sleep(poll)
