"""Hermes past one machine: several sites share intersection groups over NATS (``cic hermes --nats``).

No cluster protocol of Hermes' own: NATS carries everything, core subjects for the 20 Hz state and a
JetStream key-value bucket for the few decisions that need compare-and-set.

Subjects (``<i>``: the intersection's subject token, :func:`subject_token`; ``<site>``: a site's name):

* ``cic.<i>.status.<site>``: every status the site accepted, as the OD4 frame Hermes forwards (senderStamp =
  the vehicle's nodeId, received = when that site accepted it): the bytes every update carries.
* ``cic.<i>.members.<site>``: JSON ``[[nodeId, whoami], ...]``, the vehicles of the group connected at the
  site, on every change and every second.
* ``cic.<i>.update``: the traffic update of the intersection's owner, the message its vehicles get.
* ``cic.site.<site>``: a heartbeat, 4 per second: a site silent for 1.5 s is taken for gone.
* ``cic.<i>.control``: an operator's control-side info (POST /v1/control at any site) with the time it was
  set; every site takes the latest, and republishes what it knows every second for sites that join later.

Key-value buckets:

* ``cic-owners``, key ``i.<i>``: the owner's lease, ``{"site", "epoch"}``.  The owner renews it with an
  update on the revision it holds (compare-and-set); a site that has had no update of the owner for
  :attr:`ClusterConfig.takeover_s` takes it over the same way, with a new, larger serverEpoch, and starts
  its globalSequence at 0.  Of two sites that try at once one wins; an owner whose renewal finds another
  revision, or that sees a later epoch's update, steps down.
* ``cic-vehicles``, key ``w.<whoami token>``: ``{"nodeId", "linkSession", "sites"}``, so that a whoami is
  unique across sites (a second site refuses it with 4409 unless its linkSession is the subscription's: a
  redundant link, or a vehicle changing cells) and keeps its nodeId wherever it reconnects; key
  ``next-node-id`` hands out nodeIds.

Every site keeps a roster per group: the latest status of each vehicle (its own and the others'), in the
owner's order.  A vehicle that leaves a site stays in the roster, hidden, for
:attr:`ClusterConfig.handover_grace_s`: if it comes back at any site by then it keeps its place.  A site
that has been cut off from NATS for :attr:`ClusterConfig.cutoff_after_s` says so (log, /healthz, metrics)
and sends its vehicles updates of its own epoch in which every vehicle is inactive, never a stale status
as a fresh one; when it is back it takes its groups over with a new epoch, so that no vehicle's epoch goes
back.  Freshness of another site's status is judged by the received time that site stamped on it (edge
sites keep their clocks synchronised, as the vehicles do), so a status that NATS delivered late is stale.

:class:`ClusterHub` is the hub of a site (all of it synchronous, like :class:`~services.hermes.hub.Hub`);
:class:`NatsCluster` is the adapter that holds the NATS connection, the leases and the registry.  Without
``--nats`` neither is imported and Hermes is the single-site hub it always was.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from odvd import FrameError, TimeStamp, iter_frames
from odvd.codec import HEADER_SIZE, frame_payload, split_frames
from odvd.types.cic import Subscribe, VehicleStatus
from services.common.hermes_protocol import CLOSE_DUPLICATE, CLOSE_TRY_AGAIN
from services.hermes.hub import AWAIT_SUBSCRIBE, Client, Group, Hub, Vehicle, vehicle_json

__all__ = [
    "ClusterConfig",
    "ClusterError",
    "ClusterHub",
    "NatsCluster",
    "subject_token",
]

log = logging.getLogger(__name__)

PREFIX = "cic"
OWNERS_BUCKET = "cic-owners"
VEHICLES_BUCKET = "cic-vehicles"
NODE_ID_KEY = "next-node-id"
#: s a Subscribe of a whoami held by another site waits for that site to release it (a vehicle that closed
#: its link there and subscribes here at once) before it is refused
DUPLICATE_PATIENCE_S = 0.3
CONTROL_SUBJECT = PREFIX + ".{}.control"
MAX_CONTROL_STAMPS = 2048  # intersections whose control-side info (or its clearing) every site republishes
PENDING = 3  # a vehicle link whose Subscribe waits for the registry (another site may hold its whoami)
_PLAIN_TOKEN = re.compile(r"[A-Za-z0-9_-]{1,64}")
SITE_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")

CLUSTER_COUNTERS = (
    "cluster_statuses_published",
    "cluster_statuses_received",
    "cluster_updates_published",
    "cluster_updates_received",
    "cluster_updates_ignored",
    "cluster_dropped_malformed",
    "cluster_publish_dropped",
    "cluster_takeovers",
    "cluster_stepdowns",
    "cluster_cutoffs",
    "cluster_kv_errors",
    "cluster_site_name_clashes",
    "rejected_duplicate_remote",
    "rejected_cluster_unavailable",
)


class ClusterError(Exception):
    """NATS cannot be reached or set up for Hermes."""


def subject_token(name: str) -> str:
    """A normalised name (intersection or whoami) as one NATS subject token and KV key part: the name itself
    when it is plain ASCII letters, digits, '-' and '_', else '=' and the hex of its UTF-8 (one-to-one)."""
    if _PLAIN_TOKEN.fullmatch(name):
        return name
    return "=" + name.encode("utf-8").hex()


@dataclass(frozen=True, slots=True)
class ClusterConfig:
    """A site of a Hermes cluster.  Times in seconds."""

    servers: tuple[str, ...]
    site: str
    renew_s: float = 0.2  # the owner renews its lease this often
    takeover_s: float = 0.5  # no update of the owner for this long: take the intersection over
    heartbeat_s: float = 0.25
    site_timeout_s: float = 1.5  # a site not heard of for this long is gone
    members_s: float = 1.0  # each site republishes its members of every group this often
    handover_grace_s: float = 3.0  # a vehicle that left every site keeps its place in the group this long
    cutoff_after_s: float = 0.5  # disconnected from NATS this long: the site is cut off
    kv_timeout_s: float = 1.0
    kv_replicas: int = 1  # replicas of the key-value buckets (3 on a 3-node NATS cluster)
    connect_timeout_s: float = 2.0
    startup_timeout_s: float = 10.0  # to reach NATS and open the buckets when the site starts

    def validate(self) -> None:
        if not self.servers:
            raise ClusterError("--nats needs at least one server URL")
        if not SITE_NAME.fullmatch(self.site):
            raise ClusterError(f"--site must be 1..64 letters, digits, '-' or '_', got {self.site!r}")
        if not 0 < self.renew_s < self.takeover_s:
            raise ClusterError("the lease renewal must be shorter than the takeover time")


class ClusterLink(Protocol):
    """What a :class:`ClusterHub` needs from its NATS adapter (every call returns at once)."""

    def publish(self, subject: str, data: bytes) -> None: ...

    def join(self, cg: ClusterGroup) -> None: ...

    def leave(self, cg: ClusterGroup, owned: bool) -> None:
        """The site no longer takes part in the group (give the lease up if ``owned``)."""

    def claim(self, whoami: str, link_session: int, done: Callable[[int | None, str], None]) -> None:
        """Claim ``whoami`` for this site; ``done(nodeId, "")``, or ``done(None, "duplicate" | why)``."""

    def release(self, whoami: str) -> None: ...


class Slot:
    """A vehicle of a group as every site knows it: its latest status and the sites it is connected at."""

    __slots__ = (
        "node_id",
        "whoami",
        "frame",
        "rx",
        "seq",
        "ts",
        "stale_frame",
        "json_base",
        "listed",
        "hidden_since",
        "local",
    )

    def __init__(self, node_id: int, whoami: str) -> None:
        self.node_id = node_id
        self.whoami = whoami
        self.frame: bytes | None = None  # its latest status as forwarded (senderStamp = nodeId)
        self.rx = -math.inf  # monotonic time that status was accepted (at whichever site)
        self.seq = -1
        self.ts = -1
        self.stale_frame: bytes | None = None
        self.json_base: dict[str, Any] | None = None
        self.listed: set[str] = set()  # sites it is connected at
        self.hidden_since = math.inf  # when it stopped being connected anywhere
        self.local: Vehicle | None = None  # its subscription at this site

    def newer(self, seq: int, ts: int) -> bool:
        """A status later than the one held: a higher localSequence, or a later localTimestamp (a vehicle
        that re-subscribed somewhere may start its sequence again); a copy from a redundant link is not."""
        return seq > self.seq or ts > self.ts

    def take(self, frame: bytes, seq: int, ts: int, rx: float) -> None:
        self.frame = frame
        self.seq = seq
        self.ts = ts
        self.rx = rx
        self.stale_frame = None
        self.json_base = None


class ClusterGroup:
    """A site's part in one intersection group of the cluster."""

    __slots__ = (
        "name",
        "token",
        "status_subject",
        "update_subject",
        "members_subject",
        "lease_key",
        "slots",
        "owner",
        "epoch",
        "seq",
        "last_seq",
        "last_update",
        "last_update_bytes",
        "iso_seq",
        "force",
        "rev",
        "renewed",
        "busy",
        "owner_site",
        "idle_since",
        "members_from",
    )

    def __init__(self, name: str, site: str) -> None:
        self.name = name
        t = self.token = subject_token(name)
        self.status_subject = f"{PREFIX}.{t}.status.{site}"
        self.update_subject = f"{PREFIX}.{t}.update"  # .<site> of the owner that sends it
        self.members_subject = f"{PREFIX}.{t}.members.{site}"
        self.lease_key = f"i.{t}"
        self.slots: dict[int, Slot] = {}  # by nodeId, in the group's order
        self.owner = False  # this site holds the lease
        self.epoch = 0  # the epoch this site owns or follows (0: none yet)
        self.seq = 0  # owner: the next globalSequence
        self.last_seq = -1  # follower: the last globalSequence delivered in ``epoch``
        self.last_update = -math.inf  # monotonic time of the owner's last update (sent or received)
        self.last_update_bytes = b""
        self.iso_seq = 0  # globalSequence while cut off
        self.force = False  # take the lease over whatever it says (back from a cut-off)
        self.rev = 0  # owner: the lease revision it holds
        self.renewed = -math.inf
        self.busy = False  # a lease operation is in flight
        self.owner_site = ""
        self.idle_since = math.inf  # since when no vehicle or monitor anywhere is in it
        self.members_from: set[str] = set()  # sites whose members list of this group has come


class ClusterHub(Hub):
    """The hub of one site of a cluster: the single-site hub's rules for its own connections, and the
    group's updates built by the intersection's owner from every site's statuses (see the module doc)."""

    def __init__(self, transport: Any, *, site: str, link: ClusterLink, config: ClusterConfig, **kw: Any) -> None:
        self.site = site
        self.link = link
        self.cluster = config
        self.cgroups: dict[str, ClusterGroup] = {}
        self.by_token: dict[str, ClusterGroup] = {}
        self.sites_seen: dict[str, float] = {}
        self.cut_off = False
        self.isolated_epoch = 0
        self._sweep_tick = 0
        self.control_at: dict[str, int] = {}  # intersection -> µs its control-side info was set (anywhere)
        super().__init__(transport, **kw)
        self.started_mono = self.mono()
        for name in CLUSTER_COUNTERS:
            self.counters[name] = 0

    # -- groups -------------------------------------------------------------------------------------
    def _group(self, name: str) -> Group:
        g = super()._group(name)
        if name not in self.cgroups:
            cg = self.cgroups[name] = ClusterGroup(name, self.site)
            self.by_token[cg.token] = cg
            self.link.join(cg)
        return g

    def _maybe_drop_group(self, g: Group) -> None:
        """A site keeps a group while its roster holds anyone (the places of vehicles that left included),
        and for the handover grace after that: see :meth:`_sweep`."""

    def _slot(self, cg: ClusterGroup, node_id: int, whoami: str) -> Slot:
        s = cg.slots.get(node_id)
        if s is None:
            s = cg.slots[node_id] = Slot(node_id, whoami)
        return s

    def site_alive(self, site: str, *, warmup: bool = False) -> bool:
        """A site heard of within the site timeout (this one always).  ``warmup``: a site not heard of at
        all counts as alive until this one has listened for that long (for the whoami check)."""
        if site == self.site:
            return True
        now = self.mono()
        seen = self.sites_seen.get(site)
        if seen is None:
            return warmup and now - self.started_mono < self.cluster.site_timeout_s
        return now - seen < self.cluster.site_timeout_s

    def _visible(self, s: Slot) -> bool:
        """Connected at a live site.  While cut off, at any site it was last known at: a site that cannot
        hear the others cannot tell a vehicle that left from one it no longer hears, so it keeps showing it
        (inactive) rather than let it vanish from its vehicles' view."""
        if self.cut_off:
            return bool(s.listed)
        for site in s.listed:
            if self.site_alive(site):
                return True
        return False

    # -- subscriptions ------------------------------------------------------------------------------
    def _admit(self, client: Client, whoami: str, intersection: str, sub: Subscribe) -> None:
        if whoami in self.vehicles:  # connected here: the single-site rules (redundant link or 4409)
            super()._admit(client, whoami, intersection, sub)
            return
        if self.cut_off:
            self._reject(client, CLOSE_TRY_AGAIN, "cluster unavailable", "rejected_cluster_unavailable")
            return
        client.state = PENDING

        def done(node_id: int | None, why: str) -> None:
            self._claimed(client, whoami, intersection, sub, node_id, why)

        self.link.claim(whoami, int(sub.linkSession), done)

    def _claimed(
        self, client: Client, whoami: str, intersection: str, sub: Subscribe, node_id: int | None, why: str
    ) -> None:
        if client.state != PENDING or client not in self.clients:  # closed while the registry answered
            if node_id is not None and whoami not in self.vehicles:
                self.link.release(whoami)
            return
        client.state = AWAIT_SUBSCRIBE
        if node_id is None:
            if why == "duplicate":
                self._reject(
                    client,
                    CLOSE_DUPLICATE,
                    f"whoami {whoami} is already connected at another site",
                    "rejected_duplicate_remote",
                )
            else:
                self._reject(client, CLOSE_TRY_AGAIN, f"cluster unavailable: {why}", "rejected_cluster_unavailable")
            return
        if whoami in self.vehicles:  # another link of it subscribed here meanwhile
            super()._admit(client, whoami, intersection, sub)
            return
        self._subscribe_new(client, whoami, intersection, sub, node_id)

    def _subscribe_new(self, client: Client, whoami: str, intersection: str, sub: Subscribe, node_id: int) -> None:
        super()._subscribe_new(client, whoami, intersection, sub, node_id)
        v = self.vehicles.get(whoami)
        if v is None:
            return
        cg = self.cgroups[v.group.name]
        s = self._slot(cg, node_id, whoami)
        s.local = v
        s.listed.add(self.site)
        s.hidden_since = math.inf
        self._members_changed(cg)

    def _ack(self, client: Client, accepted: bool, node_id: int = 0, reason: str = "") -> None:
        v = client.vehicle
        epoch = self.server_epoch
        if v is not None:
            cg = self.cgroups.get(v.group.name)
            if cg is not None and cg.epoch:
                epoch = self.isolated_epoch if self.cut_off else cg.epoch
        from services.common.hermes_protocol import ack_frame

        frame = ack_frame(self.ms, accepted=accepted, node_id=node_id, server_epoch=epoch, reason=reason)
        self.transport.fanout((client,), frame)

    def _leave(self, client: Client, code: int | None, reason: str) -> None:
        v = client.vehicle
        super()._leave(client, code, reason)
        if v is None or self.vehicles.get(v.whoami) is v:
            return
        cg = self.cgroups.get(v.group.name)
        if cg is not None:
            s = cg.slots.get(v.node_id)
            if s is not None:
                s.local = None
                s.listed.discard(self.site)
            self._members_changed(cg)
        self.link.release(v.whoami)

    def members_doc(self, cg: ClusterGroup) -> bytes:
        g = self.groups.get(cg.name)
        members = [[v.node_id, v.whoami] for v in g.members] if g is not None else []
        return json.dumps(members, separators=(",", ":")).encode()

    def _members_changed(self, cg: ClusterGroup) -> None:
        self.link.publish(cg.members_subject, self.members_doc(cg))

    # -- statuses -----------------------------------------------------------------------------------
    def _accept(self, client: Client, v: Vehicle, seq: int, msg: VehicleStatus, times: Any, frame: bytes) -> None:
        super()._accept(client, v, seq, msg, times, frame)
        cg = self.cgroups[v.group.name]
        s = cg.slots.get(v.node_id)
        if s is None:
            s = self._slot(cg, v.node_id, v.whoami)
            s.local = v
            s.listed.add(self.site)
        ts = int(msg.localTimestamp)
        if s.newer(seq, ts):  # not when the vehicle's link to another site brought it first
            s.take(frame, seq, ts, v.rx)
            self.link.publish(cg.status_subject, frame)
            self.counters["cluster_statuses_published"] += 1

    def on_status(self, token: str, site: str, frame: bytes) -> None:
        """A status another site accepted."""
        cg = self.by_token.get(token)
        if cg is None:
            return
        try:
            env, msg = self.ms.decode_frame(frame)
        except (FrameError, ValueError):
            self.counters["cluster_dropped_malformed"] += 1
            return
        if env.data_type != self.id_status or msg is None:
            self.counters["cluster_dropped_malformed"] += 1
            return
        self.counters["cluster_statuses_received"] += 1
        self.sites_seen[site] = now = self.mono()
        s = self._slot(cg, env.sender_stamp, str(msg.whoami))
        if site not in s.listed and site not in cg.members_from:
            # a site sends the statuses of its own vehicles, so it has this one; once its members list has
            # come, that list says (a status still in flight when the vehicle left must not bring it back)
            s.listed.add(site)
            s.hidden_since = math.inf
        seq, ts = int(msg.localSequence), int(msg.localTimestamp)
        if s.newer(seq, ts):
            age = (self.wall_us() - env.received.to_micros()) / 1e6  # how long ago that site accepted it
            s.take(frame, seq, ts, now - age if age > 0 else now)

    def on_members(self, token: str, site: str, data: bytes) -> None:
        cg = self.by_token.get(token)
        if cg is None:
            return
        try:
            members = {int(n): str(w) for n, w in json.loads(data)}
        except (ValueError, TypeError):
            self.counters["cluster_dropped_malformed"] += 1
            return
        self.sites_seen[site] = self.mono()
        cg.members_from.add(site)
        for node_id, s in cg.slots.items():
            if site in s.listed and node_id not in members:
                s.listed.discard(site)
        for node_id, whoami in members.items():
            s = self._slot(cg, node_id, whoami)
            s.listed.add(site)
            s.hidden_since = math.inf

    def on_heartbeat(self, site: str) -> None:
        self.sites_seen[site] = self.mono()

    # -- control-side info -------------------------------------------------------------------------
    def set_control(self, body: Any) -> dict[str, Any]:
        """An operator's POST at any site: applied here and sent to every site (the owner's goes in the
        updates), stamped with the time it was set so that the latest wins everywhere."""
        result = super().set_control(body)
        name = result["intersection"]
        self.control_at[name] = at = max(self.wall_us(), self.control_at.get(name, 0) + 1)
        while len(self.control_at) > MAX_CONTROL_STAMPS:
            del self.control_at[next(iter(self.control_at))]
        self.link.publish(CONTROL_SUBJECT.format(subject_token(name)), self.control_doc(name, at))
        return result

    def control_doc(self, name: str, at: int) -> bytes:
        return json.dumps({**self.control_of(name), "setAt": at}, separators=(",", ":")).encode()

    def on_control(self, data: bytes) -> None:
        """Another site's control-side info of an intersection: taken if it was set later than ours."""
        try:
            doc = json.loads(data)
            at = int(doc.pop("setAt"))
            name = doc["intersection"]
            if not isinstance(name, str) or at <= self.control_at.get(name, 0):
                return
            super().set_control(doc)
        except (ValueError, TypeError, KeyError):  # ControlError is a ValueError
            self.counters["cluster_dropped_malformed"] += 1
            return
        self.control_at[name] = at

    # -- updates ------------------------------------------------------------------------------------
    def on_update(self, token: str, site: str, data: bytes) -> None:
        """The owner's (``site``'s) traffic update: delivered to this site's vehicles and monitors as it is."""
        cg = self.by_token.get(token)
        if cg is None or self.cut_off:
            return
        try:
            start, end = next(iter(split_frames(data)))
            env, tu = self.ms.decode_frame(data[start - HEADER_SIZE : end])
        except (FrameError, StopIteration, ValueError):
            self.counters["cluster_dropped_malformed"] += 1
            return
        if env.data_type != self.id_tu or tu is None:
            self.counters["cluster_dropped_malformed"] += 1
            return
        epoch, gseq = int(tu.serverEpoch), int(tu.globalSequence)
        self.counters["cluster_updates_received"] += 1
        if cg.owner:
            if epoch <= cg.epoch:  # a former owner that has not seen it lost the lease yet
                self.counters["cluster_updates_ignored"] += 1
                return
            self.step_down(cg, "another site took the lease with a later epoch")
        if epoch < cg.epoch or (epoch == cg.epoch and gseq <= cg.last_seq):
            self.counters["cluster_updates_ignored"] += 1
            return
        cg.epoch = epoch
        cg.last_seq = gseq
        cg.last_update = self.mono()
        cg.last_update_bytes = data
        cg.owner_site = site
        g = self.groups.get(cg.name)
        if g is None:
            return
        if g.clients:
            self.transport.fanout(g.clients, data)
            self.counters["updates_sent"] += len(g.clients)
        if g.monitors or self.all_monitors:
            shown, flags, active = self._view(cg, False)
            self._monitors(g, cg, shown, flags, active, gseq, int(tu.globalTimestamp), epoch)

    def tick(self) -> int:
        seq, ts_us = self._tick_stamp()
        tick_mono = self.mono()
        self._sweep_tick += 1
        if self._sweep_tick >= self.rate:
            self._sweep_tick = 0
            self._sweep()
        tick_ts = TimeStamp.from_micros(ts_us)
        sent = 0
        for g in list(self.groups.values()):
            cg = self.cgroups.get(g.name)
            if cg is None:
                continue
            if self.cut_off:
                epoch, gseq = self.isolated_epoch, cg.iso_seq
                cg.iso_seq += 1
            elif cg.owner:
                epoch, gseq = cg.epoch, cg.seq
                cg.seq += 1
            else:
                continue  # the owner's updates are delivered as they come (on_update)
            shown, flags, active = self._view(cg, self.cut_off)
            parts = [b""]
            for s, fresh in zip(shown, flags, strict=True):
                assert s.frame is not None
                parts.append(s.frame if fresh else self._slot_stale(s))
            control = self.controls.get(g.name)
            tu = g.tu
            tu.connectedNodes = active
            tu.globalSequence = gseq
            tu.globalTimestamp = ts_us
            tu.serverEpoch = epoch
            tu.vehicleCount = len(parts) - 1
            tu.priorityVehicle = control.priority_vehicle if control is not None else ""
            tu.forcedOrder = ",".join(control.forced_order) if control is not None else ""
            parts[0] = frame_payload(self.id_tu, self.ms.encode(tu), sent=tick_ts, received=tick_ts, sample=tick_ts)
            data = b"".join(parts)
            if not self.cut_off:
                self.link.publish(f"{cg.update_subject}.{self.site}", data)
                self.counters["cluster_updates_published"] += 1
                cg.last_update = self.mono()
            if g.clients:
                self.transport.fanout(g.clients, data)
                sent += len(g.clients)
            if g.monitors or self.all_monitors:
                self._monitors(g, cg, shown, flags, active, gseq, ts_us, epoch, at=tick_mono)
        self.counters["updates_sent"] += sent
        return seq

    def _view(self, cg: ClusterGroup, all_stale: bool) -> tuple[list[Slot], list[bool], int]:
        """The vehicles an update shows (connected at a live site, with a status), fresh or not."""
        stale_before = self.mono() - self.stale_s
        shown: list[Slot] = []
        flags: list[bool] = []
        active = 0
        for s in cg.slots.values():
            if s.frame is None or not self._visible(s):
                continue
            fresh = not all_stale and s.rx >= stale_before
            shown.append(s)
            flags.append(fresh)
            active += fresh
        return shown, flags, active

    def _slot_stale(self, s: Slot) -> bytes:
        """The slot's last status with connectionStatus = 0, built once per silence."""
        f = s.stale_frame
        if f is None:
            assert s.frame is not None
            env, msg = self.ms.decode_frame(s.frame)
            assert msg is not None  # a status this site took as one
            msg.connectionStatus = 0
            f = s.stale_frame = self.ms.reframe(env, msg, received=TimeStamp.from_micros(self.wall_us()))
        return f

    def _monitors(
        self,
        g: Group,
        cg: ClusterGroup,
        shown: list[Slot],
        flags: list[bool],
        active: int,
        gseq: int,
        ts_us: int,
        epoch: int,
        *,
        at: float | None = None,
    ) -> None:
        """The monitors' JSON of an update; ``at``: the monotonic time the update was made (the owner's tick),
        which each vehicle's ``ageMs`` is taken at (default now, the update's arrival from the owner)."""
        now = self.mono() if at is None else at
        vehicles = []
        for s, fresh in zip(shown, flags, strict=True):
            base = s.json_base
            if base is None:
                assert s.frame is not None
                _env, msg = self.ms.decode_frame(s.frame)
                assert msg is not None
                base = s.json_base = vehicle_json(s.node_id, s.whoami, msg)
            d = dict(base)
            d["active"] = fresh
            d["links"] = len(s.local.links) if s.local is not None else 0
            d["sites"] = sorted(s.listed)
            d["ageMs"] = round((now - s.rx) * 1000.0, 1)
            vehicles.append(d)
        control = self.controls.get(g.name)
        doc = {
            "connectedNodes": active,
            "globalSequence": gseq,
            "globalTimestamp": ts_us,
            "serverEpoch": epoch,
            "intersection": g.name,
            "rate": self.rate,
            "control": control.as_dict() if control is not None else {"priorityVehicle": "", "forcedOrder": []},
            "vehicles": vehicles,
            "site": self.site,
            "owner": self.site if cg.owner and not self.cut_off else cg.owner_site,
            "cutOff": self.cut_off,
        }
        text = json.dumps(doc, separators=(",", ":"), allow_nan=False)
        targets = g.monitors + self.all_monitors if g.monitors else self.all_monitors
        self.transport.fanout(targets, text)
        self.counters["monitor_updates_sent"] += len(targets)

    def _sweep(self) -> None:
        """Forget the vehicles that have been connected nowhere for the handover grace, and silent sites."""
        now = self.mono()
        grace = self.cluster.handover_grace_s
        if self.cut_off:  # nothing is learnt while cut off: nothing is forgotten either
            return
        idle: list[ClusterGroup] = []
        for cg in self.cgroups.values():
            gone = []
            for node_id, s in cg.slots.items():
                if self._visible(s):
                    s.hidden_since = math.inf
                elif s.hidden_since == math.inf:
                    s.hidden_since = now
                elif now - s.hidden_since > grace:
                    gone.append(node_id)
            for node_id in gone:
                del cg.slots[node_id]
            g = self.groups.get(cg.name)
            if g is not None and (g.members or g.monitors or g.configured or cg.slots or cg.name in self.controls):
                cg.idle_since = math.inf
            elif cg.idle_since == math.inf:
                cg.idle_since = now
            elif now - cg.idle_since > grace:  # no one anywhere for a while: leave it (and its lease)
                idle.append(cg)
        for cg in idle:
            del self.cgroups[cg.name]
            del self.by_token[cg.token]
            self.groups.pop(cg.name, None)
            owned, cg.owner = cg.owner, False
            self.link.leave(cg, owned)
        for site in [s for s, t in self.sites_seen.items() if now - t > 10 * self.cluster.site_timeout_s]:
            del self.sites_seen[site]
            for cg in self.cgroups.values():
                cg.members_from.discard(site)

    # -- ownership ----------------------------------------------------------------------------------
    def became_owner(self, cg: ClusterGroup, epoch: int, rev: int) -> None:
        """This site won the intersection's lease: its updates start at globalSequence 0 of ``epoch``."""
        order = [e.sender_stamp for e in iter_frames(cg.last_update_bytes)][1:] if cg.last_update_bytes else []
        if order:  # the former owner's order of the group: every vehicle keeps its place
            slots = cg.slots
            ordered = {n: slots[n] for n in order if n in slots}
            ordered.update((n, s) for n, s in slots.items() if n not in ordered)
            cg.slots = ordered
        was = cg.owner_site
        cg.owner = True
        cg.owner_site = self.site
        cg.epoch = epoch
        cg.seq = 0
        cg.last_seq = -1
        cg.rev = rev
        cg.renewed = cg.last_update = self.mono()
        cg.force = False
        self.counters["cluster_takeovers"] += 1
        log.info(
            "site %s owns intersection %s now (serverEpoch %d%s)",
            self.site,
            cg.name,
            epoch,
            f", after {was}" if was and was != self.site else "",
        )
        self._event("owner", intersection=cg.name, site=self.site, serverEpoch=epoch)

    def step_down(self, cg: ClusterGroup, why: str) -> None:
        if not cg.owner:
            return
        cg.owner = False
        cg.owner_site = ""  # not known until the new owner's first update (or the lease) names it
        cg.last_update = self.mono()
        self.counters["cluster_stepdowns"] += 1
        log.warning("site %s no longer owns intersection %s: %s", self.site, cg.name, why)
        self._event("owner_lost", intersection=cg.name, site=self.site, reason=why)

    def follow(self, cg: ClusterGroup, site: str, epoch: int) -> None:
        """The lease names ``site`` with ``epoch``: wait for its updates (and take no older one)."""
        cg.owner_site = site
        if epoch > cg.epoch:
            cg.epoch = epoch
            cg.last_seq = -1
        cg.last_update = self.mono()

    def set_cut_off(self, cut: bool) -> None:
        if cut == self.cut_off:
            return
        if cut:
            latest = max((cg.epoch for cg in self.cgroups.values()), default=0)
            self.isolated_epoch = max(self.wall_us(), latest + 1, self.server_epoch)
            for cg in self.cgroups.values():
                cg.owner = False
                cg.owner_site = ""  # who owns it now cannot be known from here
                cg.iso_seq = 0
            self.cut_off = True
            self.counters["cluster_cutoffs"] += 1
            log.warning(
                "site %s is cut off from NATS: its vehicles get inactive updates (serverEpoch %d) until it is back",
                self.site,
                self.isolated_epoch,
            )
            self._event("cut_off", site=self.site, serverEpoch=self.isolated_epoch)
        else:
            self.cut_off = False
            for cg in self.cgroups.values():
                cg.epoch = max(cg.epoch, self.isolated_epoch)
                cg.last_seq = -1
                cg.force = True  # take the groups over with an epoch after the isolated one
                cg.last_update = -math.inf
            log.info("site %s is back on NATS", self.site)
            self._event("reconnected", site=self.site)

    def cluster_info(self) -> dict[str, Any]:
        now = self.mono()
        silent_after = 4 * self.cluster.takeover_s
        silent = []  # groups with vehicles here that have had no update for a while (no owner has the lease)
        for cg in self.cgroups.values():
            g = self.groups.get(cg.name)
            if not cg.owner and now - cg.last_update > silent_after and g is not None and g.clients:
                silent.append(cg.name)
        return {
            "site": self.site,
            "cutOff": self.cut_off,
            "owned": sorted(cg.name for cg in self.cgroups.values() if cg.owner and not self.cut_off),
            "silent": sorted(silent),
            "sites": sorted(
                [self.site, *(s for s, t in self.sites_seen.items() if now - t < self.cluster.site_timeout_s)]
            ),
        }


class NatsCluster:
    """A site's NATS connection, its lease keeping and its whoami registry: the adapter of a
    :class:`ClusterHub` (see the module doc).  ``await start()`` connects; ``attach(hub)`` before it."""

    def __init__(self, config: ClusterConfig) -> None:
        config.validate()
        self.config = config
        self.site = config.site
        self.hub: ClusterHub | None = None
        self.nc: Any = None
        self.js: Any = None
        self.owners: Any = None
        self.vehicles: Any = None
        self._outbox: list[tuple[str, bytes]] = []
        self._wake = asyncio.Event()
        self._tasks: set[asyncio.Task[Any]] = set()
        self._loops: list[asyncio.Task[Any]] = []
        self._joined: list[ClusterGroup] = []
        self._subs: dict[str, list[Any]] = {}  # NATS subscriptions by group
        self.disconnected_at: float | None = None
        self.closing = False

    # -- life cycle ---------------------------------------------------------------------------------
    def attach(self, hub: ClusterHub) -> None:
        self.hub = hub

    async def connect(self) -> None:
        """Connect (giving up after :attr:`ClusterConfig.startup_timeout_s`: a site that cannot reach NATS
        when it starts is misconfigured; later outages are reconnected), open the buckets, listen."""
        import nats
        from nats.errors import NoServersError

        cfg = self.config
        try:
            self.nc = await asyncio.wait_for(
                nats.connect(
                    servers=list(cfg.servers),
                    name=f"hermes-{cfg.site}",
                    no_echo=True,  # a site's own statuses and updates are not sent back to it
                    allow_reconnect=True,
                    max_reconnect_attempts=-1,
                    reconnect_time_wait=0.1,
                    connect_timeout=cfg.connect_timeout_s,
                    ping_interval=1,
                    max_outstanding_pings=2,
                    pending_size=0,  # nothing is buffered while disconnected: 20 Hz state is not worth replaying
                    disconnected_cb=self._disconnected,
                    reconnected_cb=self._reconnected,
                    error_cb=self._error,
                ),
                cfg.startup_timeout_s,
            )
        except (NoServersError, OSError, TimeoutError) as exc:
            raise ClusterError(
                f"cannot connect to NATS at {','.join(cfg.servers)} within {cfg.startup_timeout_s:g} s: {exc!r}"
            ) from exc
        self.js = self.nc.jetstream(timeout=cfg.kv_timeout_s)
        self.owners = await self._bucket(OWNERS_BUCKET, "Hermes: each intersection's owner site")
        self.vehicles = await self._bucket(VEHICLES_BUCKET, "Hermes: where each whoami is connected, its nodeId")
        await self.nc.subscribe(f"{PREFIX}.site.*", cb=self._on_heartbeat)
        await self.nc.subscribe(CONTROL_SUBJECT.format("*"), cb=self._on_control)
        url = self.nc.connected_url
        log.info("site %s on NATS at %s", cfg.site, url.netloc if url else "?")

    async def _bucket(self, name: str, description: str) -> Any:
        from nats.js.api import KeyValueConfig, StorageType
        from nats.js.errors import BucketNotFoundError

        deadline = time.monotonic() + self.config.startup_timeout_s  # a new NATS cluster elects its leaders
        while True:
            try:
                try:
                    return await self.js.key_value(name)
                except BucketNotFoundError:
                    return await self.js.create_key_value(
                        KeyValueConfig(
                            bucket=name,
                            description=description,
                            history=1,
                            storage=StorageType.MEMORY,
                            replicas=self.config.kv_replicas,
                        )
                    )
            except Exception as exc:
                if isinstance(exc, BucketNotFoundError) or time.monotonic() > deadline:
                    raise ClusterError(f"cannot open the JetStream key-value bucket {name}: {exc!r}") from exc
                await asyncio.sleep(0.2)

    def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._loops = [
            loop.create_task(self._publisher(), name="hermes-nats-publish"),
            loop.create_task(self._heartbeats(), name="hermes-nats-heartbeat"),
            loop.create_task(self._leases(), name="hermes-nats-leases"),
        ]
        for cg in self._joined:
            self._spawn(self._subscribe(cg))

    async def close(self) -> None:
        """Give up the leases this site holds, send what is left, and close the connection."""
        self.closing = True
        hub = self.hub
        if self._tasks:
            await asyncio.wait(list(self._tasks), timeout=1.0)
        if self.nc is not None and self.nc.is_connected and hub is not None:
            for cg in hub.cgroups.values():
                if cg.owner:
                    with contextlib.suppress(Exception):
                        await self.owners.delete(cg.lease_key, last=cg.rev)
        await self._flush()
        for t in self._loops:
            t.cancel()
        for t in self._loops:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        if self.nc is not None:
            with contextlib.suppress(Exception):
                await self.nc.close()

    @property
    def connected(self) -> bool:
        return self.nc is not None and self.nc.is_connected

    # -- ClusterLink --------------------------------------------------------------------------------
    def publish(self, subject: str, data: bytes) -> None:
        self._outbox.append((subject, data))
        self._wake.set()

    def join(self, cg: ClusterGroup) -> None:
        self._joined.append(cg)
        if self._loops:
            self._spawn(self._subscribe(cg))

    def leave(self, cg: ClusterGroup, owned: bool) -> None:
        if cg in self._joined:
            self._joined.remove(cg)
        self._spawn(self._leave(cg, owned))

    async def _leave(self, cg: ClusterGroup, owned: bool) -> None:
        for sub in self._subs.pop(cg.name, ()):
            with contextlib.suppress(Exception):
                await sub.unsubscribe()
        if owned:
            with contextlib.suppress(Exception):
                await self.owners.delete(cg.lease_key, last=cg.rev)

    def claim(self, whoami: str, link_session: int, done: Callable[[int | None, str], None]) -> None:
        self._spawn(self._claim(whoami, link_session, done))

    def release(self, whoami: str) -> None:
        self._spawn(self._release(whoami))

    # -- publishing ---------------------------------------------------------------------------------
    async def _publisher(self) -> None:
        while True:
            await self._wake.wait()
            self._wake.clear()
            await self._flush()

    async def _flush(self) -> None:
        batch, self._outbox = self._outbox, []
        if not batch:
            return
        if not self.connected:  # dropped, not replayed: a status or an update is news only now
            if self.hub is not None:
                self.hub.counters["cluster_publish_dropped"] += len(batch)
            return
        publish = self.nc.publish
        for subject, data in batch:
            try:
                await publish(subject, data)
            except Exception:
                if self.hub is not None:
                    self.hub.counters["cluster_publish_dropped"] += 1

    async def _heartbeats(self) -> None:
        cfg = self.config
        next_members = 0.0
        subject = f"{PREFIX}.site.{self.site}"
        while True:
            hub = self.hub
            if hub is not None and self.connected:
                self.publish(subject, b"")
                now = time.monotonic()
                if now >= next_members:
                    next_members = now + cfg.members_s
                    for cg in list(hub.cgroups.values()):
                        self.publish(cg.members_subject, hub.members_doc(cg))
                    for name, at in list(hub.control_at.items()):  # for sites that joined since
                        self.publish(CONTROL_SUBJECT.format(subject_token(name)), hub.control_doc(name, at))
            await asyncio.sleep(cfg.heartbeat_s)

    # -- subscriptions ------------------------------------------------------------------------------
    async def _subscribe(self, cg: ClusterGroup) -> None:
        hub = self.hub
        assert hub is not None
        token = cg.token
        site_at = len(f"{PREFIX}.{token}.status.")

        async def on_status(msg: Any) -> None:
            hub.on_status(token, msg.subject[site_at:], msg.data)

        async def on_members(msg: Any) -> None:
            hub.on_members(token, msg.subject[site_at + 1 :], msg.data)

        update_at = len(cg.update_subject) + 1

        async def on_update(msg: Any) -> None:
            hub.on_update(token, msg.subject[update_at:], msg.data)

        subs = self._subs.setdefault(cg.name, [])
        subs.append(await self.nc.subscribe(f"{PREFIX}.{token}.status.*", cb=on_status))
        subs.append(await self.nc.subscribe(f"{PREFIX}.{token}.members.*", cb=on_members))
        subs.append(await self.nc.subscribe(f"{cg.update_subject}.*", cb=on_update))

    async def _on_control(self, msg: Any) -> None:
        if self.hub is not None:
            self.hub.on_control(msg.data)

    async def _on_heartbeat(self, msg: Any) -> None:
        site = msg.subject[len(PREFIX) + 6 :]
        if self.hub is None:
            return
        if site == self.site:  # never this process's own (no_echo): another one has taken its name
            self.hub.counters["cluster_site_name_clashes"] += 1
            if self.hub.counters["cluster_site_name_clashes"] == 1:
                log.error("another Hermes process calls itself site %s: every site needs a name of its own", site)
            return
        self.hub.on_heartbeat(site)

    # -- connection state ---------------------------------------------------------------------------
    async def _disconnected(self) -> None:
        if self.disconnected_at is None and not self.closing:
            self.disconnected_at = time.monotonic()
            log.warning("site %s lost its NATS connection; reconnecting", self.site)

    async def _reconnected(self) -> None:
        self.disconnected_at = None
        url = self.nc.connected_url
        log.info("site %s reconnected to NATS at %s", self.site, url.netloc if url else "?")
        if self.hub is not None:
            self.hub.set_cut_off(False)

    async def _error(self, exc: Exception) -> None:
        log.debug("NATS: %r", exc)

    # -- leases -------------------------------------------------------------------------------------
    async def _leases(self) -> None:
        cfg = self.config
        while True:
            await asyncio.sleep(0.05)
            hub = self.hub
            if hub is None:
                continue
            if not self.connected:
                t = self.disconnected_at
                if t is not None and time.monotonic() - t >= cfg.cutoff_after_s:
                    hub.set_cut_off(True)
                continue
            if hub.cut_off:  # connected again, but the callback has not run yet
                hub.set_cut_off(False)
            now = hub.mono()
            for cg in list(hub.cgroups.values()):
                if cg.busy:
                    continue
                if cg.owner:
                    if now - cg.renewed >= cfg.renew_s:
                        self._lease_task(cg, self._renew(cg))
                elif cg.force or now - cg.last_update >= cfg.takeover_s:
                    self._lease_task(cg, self._take_over(cg))

    def _lease_task(self, cg: ClusterGroup, coro: Any) -> None:
        cg.busy = True

        async def run() -> None:
            try:
                await coro
            finally:
                cg.busy = False

        self._spawn(run())

    async def _renew(self, cg: ClusterGroup) -> None:
        from nats.js.errors import KeyWrongLastSequenceError

        hub = self.hub
        assert hub is not None
        value = json.dumps({"site": self.site, "epoch": cg.epoch}).encode()
        try:
            rev = await self.owners.update(cg.lease_key, value, last=cg.rev)
        except KeyWrongLastSequenceError:
            hub.step_down(cg, "its lease was taken over")
            return
        except Exception as exc:  # no JetStream quorum for a moment: keep the lease and try again
            hub.counters["cluster_kv_errors"] += 1
            log.debug("lease renewal of %s failed: %r", cg.name, exc)
            return
        if cg.owner:
            cg.rev = rev
            cg.renewed = hub.mono()

    async def _take_over(self, cg: ClusterGroup) -> None:
        from nats.js.errors import KeyNotFoundError, KeyWrongLastSequenceError

        hub = self.hub
        assert hub is not None
        try:
            try:
                entry = await self.owners.get(cg.lease_key)
                cur = json.loads(entry.value)
                rev = entry.revision
            except KeyNotFoundError:
                cur, rev = None, 0
            if hub.cut_off or cg.owner:
                return
            if cur is not None and not cg.force:
                site, epoch = str(cur["site"]), int(cur["epoch"])
                if site != self.site and epoch > cg.epoch:  # a new owner whose updates have not come yet
                    hub.follow(cg, site, epoch)
                    return
            latest = max(cg.epoch, int(cur["epoch"]) if cur is not None else 0)
            epoch = max(hub.wall_us(), latest + 1)
            value = json.dumps({"site": self.site, "epoch": epoch}).encode()
            if cur is None:
                rev = await self.owners.create(cg.lease_key, value)
            else:
                rev = await self.owners.update(cg.lease_key, value, last=rev)
        except KeyWrongLastSequenceError:  # another site was quicker
            cg.force = False
            cg.last_update = hub.mono()
            return
        except Exception as exc:
            hub.counters["cluster_kv_errors"] += 1
            log.debug("taking over %s failed: %r", cg.name, exc)
            return
        if hub.cut_off:
            return
        hub.became_owner(cg, epoch, rev)

    # -- whoami registry ----------------------------------------------------------------------------
    async def _claim(self, whoami: str, link_session: int, done: Callable[[int | None, str], None]) -> None:
        try:
            node_id, why = await asyncio.wait_for(self._claim_once(whoami, link_session), 2 * self.config.kv_timeout_s)
        except Exception as exc:
            if self.hub is not None:
                self.hub.counters["cluster_kv_errors"] += 1
            node_id, why = None, f"registry: {type(exc).__name__}"
        done(node_id, why)

    async def _claim_once(self, whoami: str, link_session: int) -> tuple[int | None, str]:
        from nats.js.errors import KeyNotFoundError, KeyWrongLastSequenceError

        hub = self.hub
        assert hub is not None
        key = "w." + subject_token(whoami)
        patience = time.monotonic() + DUPLICATE_PATIENCE_S
        for _ in range(64):
            try:
                entry = await self.vehicles.get(key)
            except KeyNotFoundError:
                entry = None
            try:
                if entry is None:
                    node_id = await self._new_node_id()
                    doc = {"nodeId": node_id, "linkSession": link_session, "sites": [self.site]}
                    await self.vehicles.create(key, json.dumps(doc).encode())
                    return node_id, ""
                cur = json.loads(entry.value)
                node_id = int(cur["nodeId"])
                others = [s for s in cur.get("sites", []) if s != self.site and hub.site_alive(s, warmup=True)]
                if others and (link_session == 0 or link_session != int(cur.get("linkSession", 0))):
                    if time.monotonic() < patience:  # a vehicle changing cells: its old site may not have
                        await asyncio.sleep(0.05)  # released it yet
                        continue
                    return None, "duplicate"
                doc = {
                    "nodeId": node_id,
                    "linkSession": int(cur.get("linkSession", 0)) if others else link_session,
                    "sites": sorted({*others, self.site}),
                }
                await self.vehicles.update(key, json.dumps(doc).encode(), last=entry.revision)
                return node_id, ""
            except KeyWrongLastSequenceError:
                continue  # another site changed it meanwhile: read it again
        return None, "registry busy"

    async def _new_node_id(self) -> int:
        from nats.js.errors import KeyNotFoundError, KeyWrongLastSequenceError

        while True:
            try:
                entry = await self.vehicles.get(NODE_ID_KEY)
            except KeyNotFoundError:
                entry = None
            n = int(entry.value) if entry is not None else 1
            nxt = str(n + 1 if n < 0xFFFFFFFE else 1).encode()
            try:
                if entry is None:
                    await self.vehicles.create(NODE_ID_KEY, nxt)
                else:
                    await self.vehicles.update(NODE_ID_KEY, nxt, last=entry.revision)
                return n
            except KeyWrongLastSequenceError:
                continue

    async def _release(self, whoami: str) -> None:
        from nats.js.errors import KeyNotFoundError, KeyWrongLastSequenceError

        key = "w." + subject_token(whoami)
        for _ in range(8):
            try:
                entry = await self.vehicles.get(key)
                cur = json.loads(entry.value)
                sites = [s for s in cur.get("sites", []) if s != self.site]
                if sites == cur.get("sites"):
                    return
                cur["sites"] = sites
                await self.vehicles.update(key, json.dumps(cur).encode(), last=entry.revision)
                return
            except KeyWrongLastSequenceError:
                continue
            except KeyNotFoundError:
                return
            except Exception as exc:
                if self.hub is not None:
                    self.hub.counters["cluster_kv_errors"] += 1
                log.debug("releasing %s failed: %r", whoami, exc)
                return

    def _spawn(self, coro: Any) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._done)

    def _done(self, task: asyncio.Task[Any]) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            log.warning("NATS task failed: %r", task.exception())
