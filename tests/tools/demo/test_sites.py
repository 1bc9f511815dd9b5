"""What NATS added to the state RTT in a ``--sites`` demo, from monitor documents (tools.demo.sites.nats_extra):
the update hop and the ticks a status missed at the owner, each checked against a fleet whose figures are known.
"""

from __future__ import annotations

import pytest

from tools.demo.sites import MonitorSample, nats_extra

TICK_MS = 50.0
T0_US = 1_700_000_000_000_000


def fleet(ticks: int, *, hop_ms: float, late_from: int, scale: float = 1.0) -> list[MonitorSample]:
    """Owner e1 (vehicle A), site e2 (vehicle B), a tick every 50 ms.  A's statuses and B's before
    ``late_from`` are accepted 10 ms before a tick; B's from then on 0.3 ms before one, so that (NATS taking
    longer than that) each reaches the owner after it and waits for the next.  e2 gets every update
    ``hop_ms`` after the owner, and the probe's clock runs ``scale`` times slower than the fleet's."""
    out = []
    for k in range(ticks):
        gts = T0_US + int(k * TICK_MS * 1000)
        b_seq, b_age = k, 10.0
        if k >= late_from:  # B's status k arrives after tick k: tick k still shows k - 1 (if it came)
            b_seq, b_age = k - 1, TICK_MS + 0.3
        vehicles = (("A", k, 10.0), ("B", b_seq, b_age))
        arrival = k * TICK_MS / 1000 / scale
        for site, at in (("e1", arrival), ("e2", arrival + hop_ms / 1000 / scale)):
            out.append(MonitorSample(site, at, "X", 7, k, gts, "e1", vehicles))
    return out


def test_the_update_hop_alone_when_every_status_makes_its_tick() -> None:
    got = nats_extra(fleet(100, hop_ms=0.8, late_from=100), {"A": "e1", "B": "e2"})
    x = got["extra_state_rtt_ms"]
    assert x["p50"] == x["p99"] == pytest.approx(0.8) and x["samples"] == 99  # B's first status: tick unknown
    assert got["update_hop_ms"]["e2"]["p50"] == pytest.approx(0.8) and got["update_hop_ms"]["e2"]["samples"] == 100
    assert got["statuses_that_missed_a_tick"] == {"missed": 0, "of": 99}
    assert got["owner_site_statuses_that_missed_a_tick"] == {"missed": 0, "of": 99}
    assert got["updates_by_owner"] == {"e1": 100} and set(got["by_vehicle"]) == {"B"}


def test_a_status_that_reached_the_owner_after_its_tick_waits_one_tick_more() -> None:
    got = nats_extra(fleet(100, hop_ms=0.8, late_from=60), {"A": "e1", "B": "e2"})
    assert got["statuses_that_missed_a_tick"] == {"missed": 39, "of": 98}
    x = got["extra_state_rtt_ms"]
    assert x["p50"] == pytest.approx(0.8) and x["max"] == pytest.approx(TICK_MS + 0.8)
    assert x["p99"] == pytest.approx(TICK_MS + 0.8)
    # the owner's own vehicle never crosses NATS: none of its statuses counted, none missed a tick
    assert got["owner_site_statuses_that_missed_a_tick"] == {"missed": 0, "of": 99}


def test_scenario_milliseconds_under_a_time_scale_and_a_new_owner() -> None:
    # the probe's real clock runs half as fast as the fleet's: 0.4 real ms is 0.8 scenario ms
    got = nats_extra(fleet(20, hop_ms=0.8, late_from=20, scale=2.0), {"A": "e1", "B": "e2"}, time_scale=2.0)
    assert got["extra_state_rtt_ms"]["p50"] == pytest.approx(0.8)
    # e2 took the intersection over in epoch 8: its documents are the owner's now, e1's the other site's
    later = [
        MonitorSample(
            s.site,
            s.arrival_s + (0.0 if s.site == "e2" else 0.002),
            s.intersection,
            8,
            s.seq,
            s.global_us,
            "e2",
            s.vehicles,
        )
        for s in fleet(20, hop_ms=0.0, late_from=20)
    ]
    got = nats_extra(later, {"A": "e1", "B": "e2"})
    assert got["updates_by_owner"] == {"e2": 20} and set(got["by_vehicle"]) == {"A"}
    assert got["extra_state_rtt_ms"]["p50"] == pytest.approx(2.0)
    # a site whose documents never came: nothing made up
    assert nats_extra([s for s in later if s.site == "e2"], {"A": "e1", "B": "e2"})["extra_state_rtt_ms"]["p50"] is None
