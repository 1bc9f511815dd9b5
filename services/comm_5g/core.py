"""comm_5g's protocol core: every decision of the vehicle's 5G link, without sockets, timers or an event loop.

:class:`Comm5GCore` composes the pure parts -- the :class:`~services.comm_5g.status.StatusBuilder`, the
:class:`~services.comm_5g.sequence.SequenceFilter`, the :class:`~services.comm_5g.replay.Replayer`, the
:class:`~services.comm_5g.rtt.StateRttTracker` -- with the state of each link to Hermes.  An adapter feeds it
events with the time they happened (``now``: monotonic seconds; ``now_us``: µs since the epoch, the vehicle's
wall clock) and carries out what it returns:

* LAN inputs (:meth:`~Comm5GCore.on_position` ... :meth:`~Comm5GCore.on_controller`) feed the status;
* :meth:`~Comm5GCore.tick` (at ``freq``) gives the status frame to send on every subscribed link;
* a link's lifecycle: :meth:`~Comm5GCore.link_connecting`, :meth:`~Comm5GCore.link_open` (returns the
  Subscribe frame), :meth:`~Comm5GCore.on_message` (the SubscribeAck, then traffic updates and relays),
  :meth:`~Comm5GCore.link_down` (returns the delay before the next attempt);
* :meth:`~Comm5GCore.poll` (every few tens of ms) finds silent links and links whose SubscribeAck is late, and
  repeats the inactive LinkStatus while no link is active.

What goes on the LAN comes back as Envelopes in a :class:`Output`.  The asyncio service
(:mod:`services.comm_5g.node`) and the deployed-code simulation drive the same core.

Rules (the paper's, and what a vehicle with two modems needs):

* localSequence +1 per status, the same bytes on every subscribed link; 0 again only when the vehicle
  subscribes with no other link up;
* a TrafficUpdate goes through the one SequenceFilter shared by all links (the first copy of each
  (serverEpoch, globalSequence) wins); accepted ones are replayed as NeighbourState per other vehicle, the
  TrafficUpdate summary and a LinkStatus;
* a link is active while its updates come within ``link_timeout_ms``.  LinkStatus says status=1 only while a
  link is active *and* an accepted update was replayed on the LAN within ``link_timeout_ms``: updates that
  arrive but cannot be replayed (every one refused by the sequence filter, or its TrafficUpdate unsendable)
  leave the controllers as blind as no link at all, so after ``link_timeout_ms`` LinkStatus says 0 (with
  ``activeLinks`` still counting the links that bring updates).  When it goes to 0 it goes out at once, then
  every ``inactive_period_s``;
* one neighbour whose state cannot be put on the LAN (too big for a frame, a time a TimeStamp cannot carry)
  is one counted drop (``dropped_unencodable_replay``, logged once per node); the other neighbours, the
  TrafficUpdate and the LinkStatus of that update still go out;
* the other drops a hostile or broken peer can cause, each counted and none stopping the rest: a frame that
  does not decode (a string that is not UTF-8 included) is ``dropped_malformed`` -- a bad status is lost
  alone, a bad TrafficUpdate takes its statuses with it (see ``parse_server_message``); a TrafficUpdate
  summary that cannot be sent is ``dropped_unreplayable_update`` (its neighbours still go out, and
  LinkStatus goes to 0 as above); relays of one vehicle beyond ``RELAY_RATE_HZ`` (bursts of
  ``RELAY_BURST``, see :mod:`services.comm_5g.replay`) are ``dropped_relay_flood``; an Envelope the OD4
  session still refuses is ``dropped_unsendable_lan`` in the service (a bug of these checks).
  ``lan_active`` is what LinkStatus.status says now (a gauge in the metrics);
* a link refused as a duplicate whoami (4409) while another link is up stays a standby that retries at least
  every second.
"""

from __future__ import annotations

import logging
import math
import random
import secrets
from dataclasses import dataclass, field
from typing import Any

from odvd.codec import Envelope, TimeStamp
from odvd.errors import EncodeError
from odvd.messages import MessageSet
from odvd.types.cic import SubscribeAck
from services.comm_5g.clock import ClockOffsetEstimator
from services.comm_5g.config import Comm5GConfig, automation, vehicle_type
from services.comm_5g.replay import Replayer
from services.comm_5g.rtt import StateRttTracker
from services.comm_5g.sequence import SequenceFilter, Verdict
from services.comm_5g.status import StatusBuilder, VehicleIdentity
from services.common.backoff import Backoff
from services.common.counters import counter_dict
from services.common.geometry import Intersection
from services.common.hermes_protocol import (
    CLOSE_AUTH,
    CLOSE_DUPLICATE,
    CLOSE_NAMES,
    ParsedMessage,
    parse_server_message,
    subscribe_frame,
)
from services.common.logs import LogOnce

__all__ = ["COUNTERS", "LINK_COUNTERS", "Comm5GCore", "LinkInfo", "Output"]

log = logging.getLogger(__name__)

LINK_COUNTERS = (
    "connects",
    "connect_failures",
    "subscriptions",
    "rejected",
    "disconnects",
    "silence_aborts",
    "messages",
    "updates",
    "duplicates",
    "relays",
    "statuses_sent",
    "dropped_send_backlog",
    "send_errors",
)
COUNTERS = (
    "statuses_built",
    "statuses_without_position",
    "statuses_inputs_stale",
    "dropped_unencodable_status",
    "dropped_bad_input",
    "dropped_malformed",
    "dropped_unexpected",
    "dropped_relay_other_epoch",
    "dropped_unencodable_replay",
    "dropped_unsendable_lan",
    "incomplete_updates",
    "updates_replayed",
    "relays_replayed",
    "link_status_sent",
    "link_status_inactive_sent",
    "rejected_protocol",
    "rejected_auth",
    "rejected_duplicate",
    "rejected_rate",
    "rejected_oversize",
    "rejected_budget",
    "rejected_other",
    "handler_errors",
)
#: a refused duplicate whoami retries at least this often (it may be our own old connection, about to go)
DUPLICATE_RETRY_S = 1.0
MAX_SUBSCRIPTION_ERROR = 200  # characters of a link error in LinkStatus.subscriptionError


@dataclass
class LinkInfo:
    """One link's state, as the core sees it (read-only for callers)."""

    url: str
    index: int
    state: str = "idle"  # idle, connecting, subscribed, backoff, closed
    node_id: int = 0
    server_epoch: int = 0
    subscribed_at: float = -math.inf  # monotonic
    last_update: float = -math.inf  # monotonic time of the last TrafficUpdate received
    last_rx: float = -math.inf  # monotonic time of the last message of any kind
    last_close_code: int | None = None
    close_codes: dict[int, int] = field(default_factory=dict)  # how often each WebSocket close code ended a link
    last_error: str = ""
    counters: dict[str, int] = field(default_factory=lambda: counter_dict(LINK_COUNTERS))
    ack_deadline: float = math.inf  # monotonic time by which the SubscribeAck must come (while connecting)
    awaiting_ack: bool = False
    rejected: str | None = None  # the reason Hermes gave when it refused the subscription

    def active(self, now: float, timeout: float) -> bool:
        """Subscribed, and a TrafficUpdate came within ``timeout`` seconds."""
        return self.state == "subscribed" and now - self.last_update <= timeout

    def connection_status(self, now: float, timeout: float) -> int:
        """1 unless the link has lost its updates (a fresh subscription gets ``timeout`` to bring one)."""
        if self.state != "subscribed":
            return 0
        return 1 if now - max(self.last_update, self.subscribed_at) <= timeout else 0


@dataclass
class Output:
    """What the adapter must do after an event: send these Envelopes on the LAN, and drop these links."""

    lan: list[Envelope] = field(default_factory=list)
    abort: list[int] = field(default_factory=list)  # link indices whose connection to drop now
    close: bool = False  # (on_message) the subscription was refused: close this link once Hermes has

    def extend(self, other: Output) -> None:
        self.lan.extend(other.lan)
        self.abort.extend(other.abort)
        self.close = self.close or other.close


class Comm5GCore:
    """The comm_5g service's state and rules (see the module doc).  Not thread-safe: one loop drives it."""

    def __init__(
        self,
        config: Comm5GConfig,
        *,
        message_set: MessageSet,
        link_session: int | None = None,
        rng_backoff: random.Random | None = None,
    ) -> None:
        config.validate()
        self.config = config
        self.ms = message_set
        inter = config.intersection
        self.intersection = inter if isinstance(inter, Intersection) else Intersection.load(inter)
        self.identity = VehicleIdentity(
            config.whoami, vehicle_type(config.vehicle_type), automation(config.automation), float(config.length)
        )
        self.builder = StatusBuilder(
            self.ms,
            self.intersection,
            self.identity,
            path_name=config.path_name,
            input_max_age=config.stale_input_ms / 1e3,
        )
        self.filter = SequenceFilter(failover_after=config.failover_after_s)
        self._warn = LogOnce(log)
        self.replayer = Replayer(self.ms, config.whoami, config.sender_stamp, warn=self._warn)
        self.rtt = StateRttTracker(window=config.rtt_log_period_s)
        self.clock = ClockOffsetEstimator(
            max_uncertainty_ms=config.clock_max_uncertainty_ms,
            max_jump_ms=config.clock_max_jump_ms,
            hold_s=config.clock_hold_s,
        )
        self.links = [LinkInfo(url, i) for i, url in enumerate(config.hermes_urls)]
        self._backoff = [Backoff(config.backoff_initial_s, config.backoff_max_s, rng=rng_backoff) for _ in self.links]
        self.counters_ = counter_dict(COUNTERS)
        #: sent in the Subscribe of every link: a Hermes takes the links of one linkSession as one subscription
        self.link_session = link_session if link_session is not None else secrets.randbits(63) | 1
        self.subscribe_frame = subscribe_frame(
            self.ms,
            whoami=config.whoami,
            vehicle_type=self.identity.vehicle_type,
            automation=self.identity.automation,
            length=self.identity.length,
            intersection=self.intersection.name,
            token=config.token,
            link_session=self.link_session,
            sender_stamp=config.sender_stamp,
        )
        self._ls_cls = self.ms.cls("cic.LinkStatus")
        self.link_timeout = config.link_timeout_ms / 1e3
        self.connection_timeout = config.connection_timeout_ms / 1e3
        self.next_sequence = 0  # localSequence of the next status
        self.started = False
        self._last_ts = 0
        self._any_active = False  # what the last LinkStatus' status said (poll logs the changes)
        self._last_inactive = -math.inf
        self._last_replayed = -math.inf  # monotonic time the last accepted update was replayed on the LAN
        self._last_rtt_log = -math.inf

    # --- introspection ----------------------------------------------------------------------------
    def active_links(self, now: float) -> int:
        return sum(1 for info in self.links if info.active(now, self.link_timeout))

    def describe_links(self, now: float) -> str:
        """The health line: how many links are active and, for each one that is not, why and to which URL
        (the last error: refused with its code, cannot connect, no SubscribeAck, or waiting for updates)."""
        down = [info for info in self.links if not info.active(now, self.link_timeout)]
        text = f"{len(self.links) - len(down)} of {len(self.links)} Hermes link(s) active"
        for info in down:
            if info.state == "subscribed" and info.last_update == -math.inf:
                why = "subscribed, waiting for the first TrafficUpdate"
            elif info.state == "subscribed":
                why = f"subscribed, no TrafficUpdate for {now - info.last_update:.1f} s"
            else:
                why = info.last_error or info.state
            text += f"; {info.url}: {why}"
        return text

    def lan_active(self, now: float) -> bool:
        """What LinkStatus.status says: a link brings updates, and one was replayed on the LAN, both within
        ``link_timeout_ms`` (see the module doc)."""
        return now - self._last_replayed <= self.link_timeout and self.active_links(now) > 0

    def state_rtt(self, now: float) -> dict[str, float]:
        """Latest state RTT and p50/p99 over the window (ms), and the software share (RTT minus tick wait)."""
        n, p50, p99 = self.rtt.stats(now)
        _, s50, s99 = self.rtt.software_stats(now)
        return {
            "samples": n,
            "latest_ms": self.rtt.latest_ms,
            "p50_ms": p50,
            "p99_ms": p99,
            "software_p50_ms": s50,
            "software_p99_ms": s99,
            "total_samples": self.rtt.count,
        }

    def counters(self, now: float) -> dict[str, Any]:
        """Every counter (for the health record and the metrics)."""
        out: dict[str, Any] = dict(self.counters_)
        f = self.filter
        out["dropped_out_of_sequence"] = f.dropped_out_of_sequence
        out["dropped_duplicate"] = f.dropped_duplicate
        out["dropped_implausible"] = f.dropped_implausible
        out["resyncs"] = f.counts[Verdict.RESYNC]
        out["updates_accepted"] = sum(f.counts[v] for v in Verdict if v.accepted)
        out["epoch_changes"] = f.counts[Verdict.NEW_EPOCH] + f.counts[Verdict.FAILOVER]
        out["dropped_older_neighbour"] = self.replayer.dropped_older_neighbour
        out["skipped_repeated_neighbour"] = self.replayer.skipped_repeated_neighbour
        out["dropped_duplicate_relay"] = self.replayer.dropped_duplicate_relay
        out["reconnects"] = sum(max(0, info.counters["subscriptions"] - 1) for info in self.links)
        for info in self.links:
            for k, v in info.counters.items():
                out[k] = out.get(k, 0) + v
        out["active_links"] = self.active_links(now)
        out["lan_active"] = int(self.lan_active(now))
        out["dropped_unreplayable_update"] = self.replayer.dropped_unreplayable_update
        out["dropped_relay_flood"] = self.replayer.dropped_relay_flood
        out["links_connected"] = sum(1 for info in self.links if info.state == "subscribed")
        for info in self.links:
            out[f"link{info.index}_updates"] = info.counters["updates"]
            out[f"link{info.index}_duplicates"] = info.counters["duplicates"]
        out["state_rtt_ms"] = round(self.rtt.latest_ms, 3)
        n, p50, p99 = self.rtt.stats(now)
        out["state_rtt_p50_ms"] = round(p50, 3) if n else None
        out["state_rtt_p99_ms"] = round(p99, 3) if n else None
        out["state_rtt_samples"] = self.rtt.count
        clock = self.clock.estimate(now)
        out["clock_offset_ms"] = round(clock.offset_us / 1000.0, 3)
        out["clock_uncertainty_ms"] = round(clock.uncertainty_ms, 3) if math.isfinite(clock.uncertainty_ms) else None
        out["clock_status"] = clock.status.name.lower()
        out["clock_samples"] = self.clock.samples
        out["clock_jumps"] = self.clock.jumps
        return out

    # --- lifecycle --------------------------------------------------------------------------------
    def start(self, now: float, now_ts: TimeStamp) -> Output:
        """The service is up: the first LinkStatus (inactive: no link yet)."""
        self.started = True
        self._last_rtt_log = now
        return Output([self._link_status(now, now_ts)])

    def stop(self, now: float, now_ts: TimeStamp) -> Output:
        """The service is stopping: every link is closed, and the LAN is told the link is down."""
        self.started = False
        for info in self.links:
            info.state = "closed"
        return Output([self._link_status(now, now_ts, force_inactive=True)])

    # --- LAN inputs -------------------------------------------------------------------------------
    def _wants(self, want: int | None, sender: int) -> bool:
        return want is None or sender == want

    def _bad_input(self, what: str, exc: Exception) -> None:
        self.counters_["dropped_bad_input"] += 1
        self._warn(f"input:{what}", logging.WARNING, "dropped a bad %s input: %s", what, exc)

    def on_position(self, sender: int, lat: float, lon: float, sample_us: int, now: float) -> None:
        if self._wants(self.config.gnss_id, sender):
            try:
                self.builder.on_position(lat, lon, sample_us, now)
            except ValueError as exc:
                self._bad_input("position", exc)

    def on_heading(self, sender: int, north_heading: float, now: float) -> None:
        if self._wants(self.config.gnss_id, sender):
            try:
                self.builder.on_heading(north_heading, now)
            except ValueError as exc:
                self._bad_input("heading", exc)

    def on_speed(self, sender: int, speed: float, now: float) -> None:
        if self._wants(self.config.speed_id, sender):
            try:
                self.builder.on_speed(speed, now, wheels=self.config.gnss_id is None or sender != self.config.gnss_id)
            except ValueError as exc:
                self._bad_input("speed", exc)

    def on_acceleration(self, sender: int, acceleration: float, now: float) -> None:
        if self._wants(self.config.accel_id, sender):
            try:
                self.builder.on_acceleration(acceleration, now)
            except ValueError as exc:
                self._bad_input("acceleration", exc)

    def on_controller(self, sender: int, mode: int, path: str, now: float) -> None:
        """The controller's ``cic.ControllerState``: its mode and the path it drives (not its path position)."""
        if self._wants(self.config.controller_id, sender):
            try:
                self.builder.on_controller(mode, now, path)
            except ValueError as exc:
                self._bad_input("controller", exc)

    # --- the status sender (time-triggered) -------------------------------------------------------
    def tick(self, now: float, now_us: int) -> tuple[bytes, list[int]] | None:
        """The status to send now and the links to send it on (None: no subscribed link, or no position)."""
        links = [info.index for info in self.links if info.state == "subscribed"]
        if not links:
            return None
        ts = self._last_ts = max(now_us, self._last_ts + 1)  # unique and increasing per built status
        status = self.builder.build(now, ts, latency_ms=self.rtt.latest_ms, connection_status=1)
        if status is None:
            self.counters_["statuses_without_position"] += 1
            return None
        if status.inputsStale:
            self.counters_["statuses_inputs_stale"] += 1
        sample = TimeStamp.from_micros(status.sampleTimestamp) if status.sampleTimestamp > 0 else None
        # one status, the same bytes on every link: one localSequence for the vehicle (0 again only when it
        # subscribes with no other link up), and connectionStatus 1 while any link brings updates
        status.localSequence = self.next_sequence
        status.connectionStatus = max(self.links[i].connection_status(now, self.connection_timeout) for i in links)
        clock = self.clock.estimate(now)
        status.clockOffset = clock.offset_us
        status.clockUncertainty = clock.uncertainty_ms if math.isfinite(clock.uncertainty_ms) else -1.0
        status.clockStatus = int(clock.status)
        try:
            frame = self.ms.frame(
                status, sender_stamp=self.config.sender_stamp, sent=TimeStamp.from_micros(now_us), sample=sample
            )
        except EncodeError as exc:
            self.counters_["dropped_unencodable_status"] += 1
            self._warn("encode", logging.WARNING, "cannot encode the status: %s", exc)
            return None
        self.next_sequence += 1
        self.rtt.sent(ts, now, now_us)
        self.counters_["statuses_built"] += 1
        return frame, links

    # --- a link's lifecycle -----------------------------------------------------------------------
    def link_connecting(self, i: int, now: float) -> None:
        info = self.links[i]
        info.state = "connecting"
        info.last_close_code = None
        info.rejected = None
        info.awaiting_ack = False
        info.counters["connects"] += 1

    def link_connect_failed(self, i: int, error: str) -> None:
        """TCP, TLS or the WebSocket handshake failed (then call :meth:`link_down`)."""
        info = self.links[i]
        info.counters["connect_failures"] += 1
        info.last_error = error
        self._warn(
            f"connect:{i}", logging.WARNING, "link %s: cannot connect: %s (retrying with backoff)", info.url, error
        )

    def link_open(self, i: int, now: float) -> bytes:
        """The WebSocket is open: returns the Subscribe frame to send; the SubscribeAck is due in time."""
        info = self.links[i]
        info.awaiting_ack = True
        info.ack_deadline = now + self.config.connect_timeout_s
        return self.subscribe_frame

    def link_down(
        self, i: int, now: float, now_ts: TimeStamp, *, close_code: int | None = None, error: str | None = None
    ) -> tuple[float, Output]:
        """The link's connection ended (closed, failed or aborted): the delay before it tries again, and what
        goes on the LAN (an inactive LinkStatus when it was the last active link)."""
        info = self.links[i]
        if close_code is not None and info.last_close_code is None:
            info.last_close_code = close_code
        if error is not None:
            info.last_error = error
        code = info.last_close_code
        if error is None and info.state == "subscribed":  # closed without an error of ours: say how it ended
            info.last_error = f"closed ({code if code is not None else 'no close frame'})"
        if info.rejected is not None:
            self._rejected(info, code)
        if code is not None:
            info.close_codes[code] = info.close_codes.get(code, 0) + 1
        was = info.state
        info.state = "backoff"
        info.awaiting_ack = False
        if was == "subscribed" and self.started:
            info.counters["disconnects"] += 1
            log.info("link %s lost (close code %s)", info.url, code)
        delay = self._backoff[i].next()
        if code == CLOSE_DUPLICATE:
            delay = min(delay, DUPLICATE_RETRY_S)
        return delay, self._link_changed(now, now_ts)

    def _rejected(self, info: LinkInfo, code: int | None) -> None:
        info.last_error = f"rejected ({code}): {info.rejected}"
        self.counters_[f"rejected_{CLOSE_NAMES.get(code or 0, 'other')}"] += 1
        if code == CLOSE_DUPLICATE and any(o.state == "subscribed" for o in self.links if o is not info):
            self._warn(
                "standby",
                logging.WARNING,
                "link %s: Hermes refused a second link of %s (4409; a Hermes "
                "without linkSession?): the link stays a standby that takes over when the other one goes",
                info.url,
                self.config.whoami,
            )
            return
        level = logging.ERROR if code == CLOSE_AUTH else logging.WARNING
        self._warn(
            f"reject:{code}", level, "link %s: Hermes refused the subscription (%s): %s", info.url, code, info.rejected
        )

    def _subscribed(self, info: LinkInfo, ack: SubscribeAck, now: float, now_ts: TimeStamp) -> Output:
        info.state = "subscribed"
        info.last_error = ""  # what ended an earlier connection is no longer why the link is down
        info.awaiting_ack = False
        info.node_id = ack.nodeId
        info.server_epoch = ack.serverEpoch
        info.subscribed_at = info.last_rx = now
        info.last_update = -math.inf
        if not any(other.state == "subscribed" for other in self.links if other is not info):
            self.next_sequence = 0  # a new subscription of the vehicle: localSequence starts again at 0
        info.counters["subscriptions"] += 1
        self._backoff[info.index].reset()
        self._warn.forget(f"connect:{info.index}")
        log.info(
            "link %s subscribed as %s: nodeId %d, serverEpoch %d",
            info.url,
            self.config.whoami,
            ack.nodeId,
            ack.serverEpoch,
        )
        return self._link_changed(now, now_ts)

    # --- what Hermes sends (event-triggered) ------------------------------------------------------
    def _malformed(self, info: LinkInfo, why: str, n: int = 1) -> None:
        self.counters_["dropped_malformed"] += n
        self._warn(
            f"malformed:{info.index}",
            logging.WARNING,
            "link %s: dropped a malformed message from Hermes: %s",
            info.url,
            why,
        )
        log.debug("link %s: malformed: %s", info.url, why)

    def _count_parse(self, info: LinkInfo, parsed: ParsedMessage) -> None:
        if parsed.malformed:
            self._malformed(info, parsed.error or "malformed frame", parsed.malformed)
        if parsed.unknown:
            self.counters_["dropped_unexpected"] += parsed.unknown

    def on_message(self, i: int, message: bytes | str, now: float, now_ts: TimeStamp) -> Output:
        """One WebSocket message from Hermes on link ``i``."""
        info = self.links[i]
        info.last_rx = now
        info.counters["messages"] += 1
        out = Output()
        if isinstance(message, str):
            self._malformed(info, "text message from Hermes")
            return out
        try:
            parsed = parse_server_message(message, self.ms)
        except Exception as exc:  # a bug, not the peer: count it and keep the link
            self.counters_["handler_errors"] += 1
            self._warn("parse-bug", logging.ERROR, "error parsing a message from Hermes: %r", exc)
            return out
        self._count_parse(info, parsed)
        if info.awaiting_ack:
            if not parsed.acks:
                return out  # anything before the SubscribeAck is counted above and dropped
            ack = parsed.acks[0]
            if not ack.accepted:
                info.counters["rejected"] += 1
                info.rejected = ack.reason
                info.awaiting_ack = False
                out.close = True  # Hermes closes with its reason code right after the ack
                return out
            out.extend(self._subscribed(info, ack, now, now_ts))
            return out  # an update in the same message as the ack cannot exist: Hermes acks first
        if parsed.acks:
            self.counters_["dropped_unexpected"] += len(parsed.acks)
        if info.state != "subscribed" or not (parsed.updates or parsed.relays):
            return out
        lan = out.lan
        own = self.config.whoami
        for su in parsed.updates:
            info.counters["updates"] += 1
            info.last_update = now
            tu = su.update
            for rs in su.statuses:
                if rs.status.whoami == own:
                    st = rs.status
                    if self.rtt.received(st.localTimestamp, now, tick_us=tu.globalTimestamp) is not None:
                        # the first copy of the own status: one round trip for the clock offset
                        self.clock.sample(
                            st.localTimestamp, rs.received.to_micros(), tu.globalTimestamp, now_ts.to_micros(), now
                        )
            verdict = self.filter.check(tu.serverEpoch, tu.globalSequence, tu.globalTimestamp, now)
            if not verdict.accepted:
                if verdict is Verdict.DUPLICATE:
                    info.counters["duplicates"] += 1
                log.debug("link %s: %s update (%d, %d)", info.url, verdict.value, tu.serverEpoch, tu.globalSequence)
                continue
            if verdict in (Verdict.NEW_EPOCH, Verdict.FAILOVER):
                log.info("following serverEpoch %d (%s, via %s)", tu.serverEpoch, verdict.value, info.url)
            elif verdict is Verdict.RESYNC:
                log.warning(
                    "serverEpoch %d: globalSequence went back to %d and stayed there; following it again",
                    tu.serverEpoch,
                    tu.globalSequence,
                )
            if not su.complete:
                self.counters_["incomplete_updates"] += 1
            replayer = self.replayer
            dropped = replayer.dropped_unreplayable_neighbour
            try:
                lan.extend(replayer.update(su, now_ts, self.clock.estimate(now)))
            except Exception as exc:  # a bug: what cannot be replayed is dropped and counted in the replayer
                replayer.update_replayed = False
                self.counters_["handler_errors"] += 1
                self._warn("replay-bug", logging.ERROR, "error replaying an update: %r", exc, exc_info=True)
            self.counters_["dropped_unencodable_replay"] += replayer.dropped_unreplayable_neighbour - dropped
            if replayer.update_replayed:
                self.counters_["updates_replayed"] += 1
                self._last_replayed = now
            lan.append(self._link_status(now, now_ts))
        for rs in parsed.relays:
            info.counters["relays"] += 1
            if rs.status.whoami == own:
                st = rs.status
                if self.rtt.received(st.localTimestamp, now) is not None:
                    # relayed as soon as Hermes accepted it: t3 = t2 (no tick to wait for)
                    t2 = rs.received.to_micros()
                    self.clock.sample(st.localTimestamp, t2, t2, now_ts.to_micros(), now)
                continue
            if self.filter.epoch is not None and info.server_epoch != self.filter.epoch:
                self.counters_["dropped_relay_other_epoch"] += 1
                continue
            replayer = self.replayer
            dropped = replayer.dropped_unreplayable_neighbour
            try:
                relayed = replayer.relay(rs, now_ts, self.clock.estimate(now), now=now)
            except Exception as exc:  # a bug: what cannot be replayed is dropped and counted in the replayer
                self.counters_["handler_errors"] += 1
                self._warn("relay-bug", logging.ERROR, "error replaying a relay: %r", exc, exc_info=True)
                continue
            self.counters_["dropped_unencodable_replay"] += replayer.dropped_unreplayable_neighbour - dropped
            if relayed is not None:
                lan.append(relayed)
                self.counters_["relays_replayed"] += 1
        return out

    def lan_send_failed(self, env: Envelope, exc: EncodeError) -> None:
        """The adapter could not send an Envelope the core returned (a bug of the core's checks): counted."""
        self.counters_["dropped_unsendable_lan"] += 1
        self._warn(
            f"lan-send:{env.data_type}", logging.ERROR, "cannot send a dataType %d on the LAN: %s", env.data_type, exc
        )

    # --- link status ------------------------------------------------------------------------------
    def _link_changed(self, now: float, now_ts: TimeStamp) -> Output:
        """A link subscribed or went down: with no active link left, tell the LAN at once."""
        out = Output()
        if self.started and not self.lan_active(now):
            self._any_active = False
            out.lan.append(self._link_status(now, now_ts))
        return out

    def _link_status(self, now: float, now_ts: TimeStamp, *, force_inactive: bool = False) -> Envelope:
        active = 0 if force_inactive else self.active_links(now)
        up = active > 0 and now - self._last_replayed <= self.link_timeout
        n, p50, p99 = self.rtt.stats(now)
        ctx = self.replayer.context
        clock = self.clock.estimate(now)
        node_id, subscription_error = self._subscription()
        msg = self._ls_cls(
            status=1 if up else 0,
            stateRtt=self.rtt.latest_ms,
            stateRttP50=p50 if n else 0.0,
            stateRttP99=p99 if n else 0.0,
            connectedNodes=ctx.connected_nodes,
            serverEpoch=ctx.server_epoch,
            globalSequence=ctx.global_sequence,
            activeLinks=active,
            droppedOutOfSequence=self.filter.dropped_out_of_sequence,
            clockOffset=clock.offset_us,
            clockUncertainty=clock.uncertainty_ms if math.isfinite(clock.uncertainty_ms) else -1.0,
            clockStatus=int(clock.status),
            clockReason=clock.reason,
            nodeId=node_id,
            subscriptionError=subscription_error,
        )
        self.counters_["link_status_sent"] += 1
        if not up:
            self._last_inactive = now
            self.counters_["link_status_inactive_sent"] += 1
        return self.ms.envelope(msg, sender_stamp=self.config.sender_stamp, sent=now_ts)

    def _subscription(self) -> tuple[int, str]:
        """(nodeId of the first subscribed link, "") or, with none subscribed, (0, the first link error there is,
        cut to :data:`MAX_SUBSCRIPTION_ERROR` characters: an exception's text has no bound of its own)."""
        for info in self.links:
            if info.state == "subscribed":
                return info.node_id, ""
        error = next((info.last_error for info in self.links if info.last_error), "")
        return 0, error[:MAX_SUBSCRIPTION_ERROR]

    def poll(self, now: float, now_ts: TimeStamp) -> Output:
        """Timeouts: the inactive LinkStatus repeated, silent links and late SubscribeAcks to drop."""
        cfg = self.config
        out = Output()
        active = self.active_links(now)
        up = self.lan_active(now)
        if not up:
            if self._any_active or now - self._last_inactive >= cfg.inactive_period_s - 1e-6:
                if self._any_active:
                    if active:
                        log.warning(
                            "updates from Hermes arrive on %d link(s) but none was replayed on the LAN for %.0f ms: "
                            "LinkStatus inactive",
                            active,
                            (now - self._last_replayed) * 1e3,
                        )
                    else:
                        log.info("no active Hermes link: LinkStatus inactive")
                out.lan.append(self._link_status(now, now_ts))
        elif not self._any_active:
            log.info("Hermes link active (%d of %d)", active, len(self.links))
        self._any_active = up
        for info in self.links:
            if info.state == "subscribed" and now - info.last_rx > cfg.silence_timeout_s:
                info.counters["silence_aborts"] += 1
                log.info("link %s silent for %.1f s: reconnecting", info.url, now - info.last_rx)
                info.last_rx = now  # once per silence
                out.abort.append(info.index)
            elif info.awaiting_ack and now > info.ack_deadline:
                info.awaiting_ack = False
                info.last_error = "no SubscribeAck in time"
                self._warn(
                    f"ack-timeout:{info.index}",
                    logging.WARNING,
                    "link %s: no SubscribeAck within %.1f s",
                    info.url,
                    cfg.connect_timeout_s,
                )
                out.abort.append(info.index)
        if now - self._last_rtt_log >= cfg.rtt_log_period_s:
            self._last_rtt_log = now
            self._log_rtt(now)
        return out

    def _log_rtt(self, now: float) -> None:
        n, p50, p99 = self.rtt.stats(now)
        if n:
            _, s50, s99 = self.rtt.software_stats(now)
            log.info(
                "state RTT over %.0f s: p50 %.1f ms, p99 %.1f ms (%d samples; software share p50 %.1f, p99 %.1f ms)",
                self.config.rtt_log_period_s,
                p50,
                p99,
                n,
                s50,
                s99,
            )
        else:
            log.info("state RTT: no samples in the last %.0f s", self.config.rtt_log_period_s)
