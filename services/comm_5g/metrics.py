"""comm_5g's counters and state RTT as Prometheus metrics (``--metrics-port``).  Imported only when used."""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator
from http.server import ThreadingHTTPServer
from typing import Any

from prometheus_client import CollectorRegistry
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.exposition import MetricsHandler
from prometheus_client.registry import Collector

__all__ = ["Comm5GCollector", "MetricsServer", "new_registry", "serve_metrics"]

#: counters that are gauges (the rest only grow)
_GAUGES = {"active_links", "lan_active", "links_connected", "state_rtt_ms", "state_rtt_p50_ms", "state_rtt_p99_ms"}


class Comm5GCollector(Collector):
    """Reads the snapshot of counters and state RTT that the service's event loop refreshes (the scrape runs
    in another thread, so it never touches the live state)."""

    def __init__(self, comm: Any) -> None:
        self.comm = comm

    def collect(self) -> Iterator[Any]:
        counters, rtt = self.comm.metrics_snapshot
        whoami = self.comm.config.whoami
        for name, value in sorted(counters.items()):
            if not isinstance(value, int | float) or isinstance(value, bool):
                continue
            if name in _GAUGES:
                continue
            c = CounterMetricFamily(f"comm5g_{name}", f"comm_5g counter {name}", labels=["whoami"])
            c.add_metric([whoami], float(value))
            yield c
        g = GaugeMetricFamily(
            "comm5g_state_rtt_ms", "state RTT (ms): latest, and p50/p99 over the log window", labels=["whoami", "stat"]
        )
        for stat in ("latest_ms", "p50_ms", "p99_ms", "software_p50_ms", "software_p99_ms"):
            v = rtt[stat]
            if isinstance(v, float) and math.isfinite(v):
                g.add_metric([whoami, stat.removesuffix("_ms")], v)
        yield g
        a = GaugeMetricFamily("comm5g_active_links", "Hermes links with a recent traffic update", labels=["whoami"])
        a.add_metric([whoami], float(counters.get("active_links", 0)))
        yield a
        lc = GaugeMetricFamily("comm5g_links_connected", "Hermes links subscribed (connected)", labels=["whoami"])
        lc.add_metric([whoami], float(counters.get("links_connected", 0)))
        yield lc
        la = GaugeMetricFamily(
            "comm5g_lan_active",
            "what LinkStatus.status says: 1 while a link brings updates and one was replayed on the LAN",
            labels=["whoami"],
        )
        la.add_metric([whoami], float(counters.get("lan_active", 0)))
        yield la


def new_registry(comm: Any) -> CollectorRegistry:
    reg = CollectorRegistry(auto_describe=False)
    reg.register(Comm5GCollector(comm))
    return reg


class MetricsServer:
    def __init__(self, server: ThreadingHTTPServer, thread: threading.Thread) -> None:
        self.server = server
        self.thread = thread

    @property
    def port(self) -> int:
        return int(self.server.server_address[1])

    def shutdown(self) -> None:
        self.server.shutdown()
        self.server.server_close()
        self.thread.join(timeout=2)


def serve_metrics(comm: Any, host: str, port: int) -> MetricsServer:
    """Serve ``/metrics`` on host:port in a daemon thread."""
    handler = MetricsHandler.factory(new_registry(comm))
    server = ThreadingHTTPServer((host, port), handler)
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, name="comm5g-metrics", daemon=True)
    thread.start()
    return MetricsServer(server, thread)
