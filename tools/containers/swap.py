"""Replace one running service container with another image, keeping its place in the vehicle.

:func:`replacement_config` is pure: from the old container's and images' inspect data it builds the
engine's create-container body for the new one.  It keeps what compose (or the operator) gave the old
container -- its environment, command, labels, mounts, devices, network(s) and aliases, restart policy --
and drops what only came from the old image (its PATH, entrypoint, user, healthcheck), so an OpenDLV
device image starts with its own defaults.  :func:`swap_container` does the engine work: stop the old one,
start the new one under the same name, wait until it is healthy, and roll back if it is not.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from tools.containers.engine import DeployError, HealthWait, wait_healthy

if TYPE_CHECKING:
    from docker import DockerClient
    from docker.models.containers import Container

__all__ = [
    "LABEL_SWAPPED_FROM",
    "ORIGINAL_LABELS",
    "Original",
    "SwapResult",
    "original_of",
    "replacement_config",
    "swap_container",
]

log = logging.getLogger(__name__)

LABEL_SWAPPED_FROM = "cic.swapped-from"  # the image compose ran before the first swap
LABEL_SWAPPED_FROM_CMD = "cic.swapped-from.cmd"  # its command (JSON; null: that image's own)
LABEL_SWAPPED_FROM_ENTRYPOINT = "cic.swapped-from.entrypoint"  # its entrypoint (JSON; null: the image's own)
ORIGINAL_LABELS = (LABEL_SWAPPED_FROM, LABEL_SWAPPED_FROM_CMD, LABEL_SWAPPED_FROM_ENTRYPOINT)
STOP_TIMEOUT_S = 10
_SPECIAL_NETWORK_MODES = ("host", "none", "default", "bridge")


@dataclass
class Replacement:
    """The create body of the new container, and the networks to connect after it is created."""

    config: dict[str, Any]
    extra_networks: list[tuple[str, dict[str, Any]]] = field(default_factory=list)


def _endpoint(settings: dict[str, Any], old_id: str) -> dict[str, Any]:
    aliases = [a for a in settings.get("Aliases") or [] if a and not old_id.startswith(a)]
    ep: dict[str, Any] = {"Aliases": aliases}
    ipam = settings.get("IPAMConfig")
    if ipam:
        ep["IPAMConfig"] = {k: v for k, v in ipam.items() if v}
    return ep


def _set_by_compose(cfg: dict[str, Any], img: dict[str, Any], key: str) -> bool:
    """Whether the container's ``key`` (Cmd, Entrypoint) was set by compose or the operator, not the image."""
    return (cfg.get(key) or None) != (img.get(key) or None)


def replacement_config(
    old: dict[str, Any],
    old_image: dict[str, Any],
    new_image: str,
    *,
    command: Sequence[str] | None = None,
    entrypoint: Sequence[str] | None = None,
    restore: bool = False,
) -> Replacement:
    """The create-container body that puts ``new_image`` in the place of the container ``old``.

    ``old`` and ``old_image`` are the engine's inspect data of the running container and of its image.
    ``command`` replaces the command (default: the old one if compose or the operator set it, else the new
    image's own); ``entrypoint`` likewise.  The first swap of a container records what compose made (its
    image, command and entrypoint: :data:`ORIGINAL_LABELS`), later swaps keep that record, and ``restore``
    (see :func:`original_of`) drops it.
    """
    cfg = old.get("Config") or {}
    img = old_image.get("Config") or {}
    image_env = set(img.get("Env") or [])
    body: dict[str, Any] = {"Image": new_image}
    body["Env"] = [e for e in cfg.get("Env") or [] if e not in image_env]
    for key, given in (("Cmd", command), ("Entrypoint", entrypoint)):
        if given is not None:
            body[key] = list(given)
        elif not restore and _set_by_compose(cfg, img, key):
            body[key] = cfg.get(key)
    image_labels = img.get("Labels") or {}
    labels = {k: v for k, v in (cfg.get("Labels") or {}).items() if image_labels.get(k) != v}
    if restore:  # back to what compose made: no trace of the swaps
        for key in ORIGINAL_LABELS:
            labels.pop(key, None)
    elif LABEL_SWAPPED_FROM not in labels:  # the first swap: remember what compose made, for swap --back
        labels[LABEL_SWAPPED_FROM] = str(cfg.get("Image") or old.get("Image") or "")
        for label, key in ((LABEL_SWAPPED_FROM_CMD, "Cmd"), (LABEL_SWAPPED_FROM_ENTRYPOINT, "Entrypoint")):
            labels[label] = json.dumps(cfg.get(key) if _set_by_compose(cfg, img, key) else None)
    body["Labels"] = labels
    for key in ("User", "WorkingDir", "StopSignal"):
        if cfg.get(key) and cfg.get(key) != img.get(key):
            body[key] = cfg[key]
    if cfg.get("Healthcheck") and cfg.get("Healthcheck") != img.get("Healthcheck"):
        body["Healthcheck"] = cfg["Healthcheck"]  # set by compose for this service: keep it
    for key in ("Tty", "OpenStdin", "StopTimeout"):
        if key in cfg and cfg[key] not in (None, False):
            body[key] = cfg[key]
    host = dict(old.get("HostConfig") or {})
    body["HostConfig"] = host
    out = Replacement(body)
    mode = str(host.get("NetworkMode") or "")
    if mode in ("host", "none") or mode.startswith("container:"):
        return out
    old_id = str(old.get("Id") or "")
    nets = list(((old.get("NetworkSettings") or {}).get("Networks") or {}).items())
    if not nets:
        return out
    # The first network at create time (the one NetworkMode names, if it is among them), the rest after.
    nets.sort(key=lambda kv: (kv[0] != mode, kv[0]))
    first_name, first = nets[0]
    body["HostConfig"]["NetworkMode"] = first_name
    body["NetworkingConfig"] = {"EndpointsConfig": {first_name: _endpoint(first, old_id)}}
    out.extra_networks = [(name, _endpoint(s, old_id)) for name, s in nets[1:]]
    return out


@dataclass(frozen=True)
class Original:
    """What compose ran before a container was first swapped: where ``swap --back`` returns."""

    image: str
    command: list[str] | None
    entrypoint: list[str] | None


def original_of(labels: dict[str, str]) -> Original:
    """The record of :func:`replacement_config` in a swapped container's labels; DeployError if it has none."""
    image = labels.get(LABEL_SWAPPED_FROM)
    if not image:
        raise DeployError("this container was never swapped (no cic.swapped-from label): nothing to go back to")
    if LABEL_SWAPPED_FROM_CMD not in labels:  # swapped by a cic that kept no command: do not guess it
        raise DeployError(
            f"the swap record names {image} but not its command: `docker compose up -d SERVICE` recreates it"
        )
    try:
        cmd = json.loads(labels.get(LABEL_SWAPPED_FROM_CMD, "null"))
        ep = json.loads(labels.get(LABEL_SWAPPED_FROM_ENTRYPOINT, "null"))
    except ValueError as exc:
        raise DeployError(f"the swap record in the container's labels is damaged: {exc}") from exc
    for name, value in (("command", cmd), ("entrypoint", ep)):
        if value is not None and not (isinstance(value, list) and all(isinstance(a, str) for a in value)):
            raise DeployError(f"the swap record's {name} is not a list of strings: {value!r}")
    return Original(image, cmd, ep)


@dataclass
class SwapResult:
    ok: bool
    service: str
    name: str
    old_image: str
    new_image: str
    health: HealthWait | None
    rolled_back: bool = False
    rollback_health: HealthWait | None = None
    message: str = ""


def _image_attrs(cl: DockerClient, ref: str, *, pull: bool) -> dict[str, Any]:
    from docker.errors import APIError, ImageNotFound

    try:
        return dict(cl.api.inspect_image(ref))
    except ImageNotFound:
        if not pull:
            raise DeployError(
                f"image {ref!r} is not on this machine (docker pull / docker load it, or --pull)"
            ) from None
    try:
        cl.images.pull(ref)
        return dict(cl.api.inspect_image(ref))
    except (APIError, ImageNotFound) as exc:
        raise DeployError(f"cannot pull image {ref!r}: {exc}") from exc


def swap_container(
    cl: DockerClient,
    old: Container,
    image: str,
    *,
    command: Sequence[str] | None = None,
    entrypoint: Sequence[str] | None = None,
    timeout: float = 60.0,
    settle: float = 5.0,
    keep_old: bool = False,
    pull: bool = False,
    restore: bool = False,
    say: Callable[[str], None] = print,
) -> SwapResult:
    """Stop ``old``, start ``image`` in its place under the same name, keep it if it becomes healthy in
    ``timeout`` s; otherwise remove it and start the old container again (rolled back)."""
    from docker.errors import APIError, NotFound

    old.reload()
    attrs = old.attrs
    name = old.name
    service = str(old.labels.get("cic.service") or old.labels.get("com.docker.compose.service") or name)
    old_image_ref = str((attrs.get("Config") or {}).get("Image") or attrs.get("Image"))
    old_image = _image_attrs(cl, str(attrs.get("Image")), pull=False)
    _image_attrs(cl, image, pull=pull)
    rep = replacement_config(attrs, old_image, image, command=command, entrypoint=entrypoint, restore=restore)
    result = SwapResult(False, service, name, old_image_ref, image, None)
    parked = f"{name}-swapped-{int(time.time())}"

    say(f"stopping {name} ({old_image_ref})")
    old.stop(timeout=STOP_TIMEOUT_S)
    old.rename(parked)
    new_id: str | None = None
    try:
        try:
            created = cl.api.create_container_from_config(rep.config, name=name)
            new_id = str(created["Id"])
            for net, ep in rep.extra_networks:
                ipv4 = (ep.get("IPAMConfig") or {}).get("IPv4Address")
                cl.api.connect_container_to_network(new_id, net, aliases=ep.get("Aliases") or None, ipv4_address=ipv4)
            say(f"starting {name} from {image}")
            cl.api.start(new_id)
            result.health = wait_healthy(cl, new_id, timeout=timeout, settle=settle)
        except (APIError, NotFound) as exc:
            result.health = HealthWait(False, f"engine error: {exc}", 0.0)
    except BaseException:  # interrupted (Ctrl-C) or an SDK failure: the old container must not stay down
        _roll_back(cl, old, name, new_id, say)
        raise
    if result.health.ok:
        say(f"{name} is {result.health.why} after {result.health.waited_s:.1f} s")
        if not keep_old:
            old.remove()
        else:
            say(f"the old container is kept as {parked}")
        result.ok = True
        result.message = f"{service}: {old_image_ref} -> {image}"
        return result

    say(f"{name} from {image} failed: {result.health.why}; rolling back")
    _roll_back(cl, old, name, new_id, say)
    result.rolled_back = True
    result.rollback_health = wait_healthy(cl, old.id, timeout=timeout, settle=settle)
    result.message = (
        f"{service}: {image} was not healthy ({result.health.why}); rolled back to {old_image_ref} "
        f"({result.rollback_health.why})"
    )
    return result


def _roll_back(cl: DockerClient, old: Container, name: str, new_id: str | None, say: Callable[[str], None]) -> None:
    """Remove the new container (showing the end of its log) and start the old one under its name again."""
    from docker.errors import APIError, NotFound

    if new_id is not None:
        try:
            tail = cl.api.logs(new_id, tail=20).decode(errors="replace").rstrip()
            if tail:
                say("last lines of the new container's log:\n" + tail)
            cl.api.remove_container(new_id, force=True)
        except (APIError, NotFound) as exc:
            log.warning("cannot remove the failed container %s: %s", new_id[:12], exc)
    old.rename(name)
    old.start()
