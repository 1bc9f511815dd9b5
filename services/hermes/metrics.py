"""Prometheus text for GET /metrics, computed at scrape time from the hub's counters (nothing on the hot path)."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector

from services.hermes.hub import COUNTER_NAMES, DROP_REASONS, Hub

__all__ = ["HermesCollector", "render_metrics"]

_REJECT_REASONS = {
    "rejected_protocol": "protocol",
    "rejected_bad_token": "bad_token",
    "rejected_duplicate_whoami": "duplicate_whoami",
    "rejected_too_many_links": "too_many_links",
    "closed_malformed": "malformed",
    "closed_rate_limit": "rate_limit",
    "closed_oversize": "oversize",
    "closed_subscribe_timeout": "subscribe_timeout",
    "closed_budget": "budget",
}
_PLAIN = (
    set(COUNTER_NAMES)
    - set(DROP_REASONS)
    - set(_REJECT_REASONS)
    - {
        "connections_vehicle",
        "connections_monitor",
        "updates_sent",
        "monitor_updates_sent",
        "relays_sent",
    }
)


class HermesCollector(Collector):
    """Collects from a hub and a function giving per-client queue state ``(kind, name, depth, buffered, dropped)``."""

    def __init__(
        self,
        hub: Hub,
        clients: Callable[[], Iterable[tuple[str, str, int, int, int]]],
        extra: Callable[[], dict[str, float]],
        ticks: Callable[[], tuple[list[tuple[str, float]], float]] | None = None,
    ) -> None:
        self.hub = hub
        self.clients = clients
        self.extra = extra
        self.ticks = ticks

    def collect(self) -> Iterable[Metric]:
        c = self.hub.counters
        open_ = GaugeMetricFamily("hermes_connections_open", "Open connections", labels=["kind"])
        kinds = {"vehicle": 0, "monitor": 0}
        subscribed = 0
        for client in self.hub.clients:
            kinds[client.kind] = kinds.get(client.kind, 0) + 1
        subscribed = len(self.hub.vehicles)
        for k, n in kinds.items():
            open_.add_metric([k], n)
        yield open_
        yield GaugeMetricFamily("hermes_vehicles_subscribed", "Vehicles subscribed now", value=subscribed)
        redundant = sum(len(v.links) - 1 for v in self.hub.vehicles.values())
        yield GaugeMetricFamily(
            "hermes_redundant_links", "Open vehicle links beyond each vehicle's first", value=redundant
        )
        total = CounterMetricFamily("hermes_connections", "Connections accepted", labels=["kind"])
        total.add_metric(["vehicle"], c["connections_vehicle"])
        total.add_metric(["monitor"], c["connections_monitor"])
        yield total
        sent = CounterMetricFamily("hermes_updates_sent", "Messages sent, by kind", labels=["kind"])
        sent.add_metric(["traffic_update"], c["updates_sent"])
        sent.add_metric(["monitor"], c["monitor_updates_sent"])
        sent.add_metric(["relay"], c["relays_sent"])
        yield sent
        drops = CounterMetricFamily("hermes_dropped", "Frames or updates dropped, by reason", labels=["reason"])
        for key, reason in DROP_REASONS.items():
            drops.add_metric([reason], c[key])
        yield drops
        rej = CounterMetricFamily(
            "hermes_closed", "Connections Hermes rejected or closed, by reason", labels=["reason"]
        )
        for key, reason in _REJECT_REASONS.items():
            rej.add_metric([reason], c[key])
        yield rej
        for key in sorted(_PLAIN):
            yield CounterMetricFamily(f"hermes_{key}", key.replace("_", " "), value=c[key])
        yield GaugeMetricFamily(
            "hermes_node_ids_remembered", "nodeIds kept for vehicles that left (bounded)", value=len(self.hub.node_ids)
        )
        yield GaugeMetricFamily("hermes_global_sequence", "Next globalSequence", value=self.hub.global_sequence)
        yield GaugeMetricFamily("hermes_server_epoch_microseconds", "serverEpoch", value=self.hub.server_epoch)
        depth = GaugeMetricFamily(
            "hermes_client_queue_depth", "Updates waiting in a client's send queue", labels=["kind", "client"]
        )
        buffered = GaugeMetricFamily(
            "hermes_client_write_buffer_bytes", "Bytes in a client's transport buffer", labels=["kind", "client"]
        )
        dropped = CounterMetricFamily(
            "hermes_client_dropped", "Updates a slow client lost (oldest first)", labels=["kind", "client"]
        )
        for kind, name, d, b, n in self.clients():
            depth.add_metric([kind, name], d)
            buffered.add_metric([kind, name], b)
            dropped.add_metric([kind, name], n)
        yield depth
        yield buffered
        yield dropped
        if self.ticks is not None:
            buckets, tick_sum = self.ticks()
            yield HistogramMetricFamily(
                "hermes_tick_seconds",
                "Time one traffic update takes to build and write to every client",
                buckets=buckets,
                sum_value=tick_sum,
            )
        for key, value in self.extra().items():
            yield GaugeMetricFamily(f"hermes_{key}", key.replace("_", " "), value=value)


def render_metrics(registry: CollectorRegistry) -> bytes:
    return generate_latest(registry)


def new_registry(collector: Any) -> CollectorRegistry:
    reg = CollectorRegistry(auto_describe=False)
    reg.register(collector)
    return reg
