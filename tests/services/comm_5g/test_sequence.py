"""The sequence rules: which traffic updates and neighbour states comm_5g lets onto the LAN."""

from __future__ import annotations

import math
from pathlib import Path

from hypothesis import given, settings
from hypothesis import strategies as st

from odvd import default_message_set
from services.comm_5g.sequence import NeighbourFilter, SequenceFilter, Verdict, compare_status
from tests.support.hermes import vehicle_status as status

ms = default_message_set()
ROOT = Path(__file__).resolve().parents[3]
INTERSECTION = ROOT / "scenarios" / "astazero-intersection.yaml"


def test_sequence_rule_within_an_epoch() -> None:
    f = SequenceFilter()
    assert f.check(100, 5, 1, 0.0) is Verdict.FIRST
    assert f.check(100, 6, 2, 0.05) is Verdict.ACCEPT
    assert f.check(100, 6, 2, 0.06) is Verdict.DUPLICATE  # the copy from the other link
    assert f.check(100, 4, 0, 0.07) is Verdict.OUT_OF_SEQUENCE  # a late predecessor never accepted
    assert f.check(100, 5, 1, 0.07) is Verdict.DUPLICATE
    assert f.check(100, 9, 3, 0.1) is Verdict.ACCEPT  # gaps are fine
    assert f.check(100, 7, 2, 0.1) is Verdict.OUT_OF_SEQUENCE
    assert (f.epoch, f.sequence) == (100, 9)
    assert f.dropped_out_of_sequence == 2 and f.dropped_duplicate == 2


def test_restart_gives_a_new_epoch_and_the_sequence_starts_again() -> None:
    f = SequenceFilter()
    f.check(100, 500, 10, 0.0)
    assert f.check(200, 0, 11, 0.05) is Verdict.NEW_EPOCH
    assert f.check(200, 1, 12, 0.1) is Verdict.ACCEPT
    assert f.check(100, 501, 13, 0.1) is Verdict.OLD_EPOCH  # the dead server's late update
    assert f.dropped_out_of_sequence == 1


def test_failover_to_a_smaller_epoch_only_after_silence_and_with_a_later_timestamp() -> None:
    f = SequenceFilter(failover_after=1.0)
    f.check(200, 10, 5_000_000, 0.0)
    assert f.check(100, 50, 5_100_000, 0.5) is Verdict.OLD_EPOCH  # the current server is alive
    assert f.check(100, 51, 4_000_000, 2.0) is Verdict.OLD_EPOCH  # silent, but this update is older
    assert f.check(100, 52, 6_000_000, 2.0) is Verdict.FAILOVER
    assert f.check(100, 53, 6_050_000, 2.05) is Verdict.ACCEPT
    # the larger epoch is back (its link stalled and now releases held updates): not while 100 is alive
    assert f.check(200, 11, 5_050_000, 2.1) is Verdict.OLD_EPOCH
    assert f.check(100, 52, 6_000_000, 2.1) is Verdict.DUPLICATE
    assert f.check(100, 40, 6_000_000, 4.0) is Verdict.OUT_OF_SEQUENCE  # a late predecessor, even when silent
    assert f.check(300, 0, 7_000_000, 4.0) is Verdict.NEW_EPOCH  # a server that just started


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([1, 2, 3]), st.integers(0, 30)), max_size=80))
def test_accepted_keys_are_unique_and_increase_within_an_epoch(stream: list[tuple[int, int]]) -> None:
    f = SequenceFilter(resync_after=math.inf)  # (a resync follows a sequence back on purpose: tested below)
    seen: set[tuple[int, int]] = set()
    last: dict[int, int] = {}
    for i, (epoch, seq) in enumerate(stream):
        if f.check(epoch, seq, i, i * 0.05).accepted:
            assert (epoch, seq) not in seen
            assert seq > last.get(epoch, -1)
            seen.add((epoch, seq))
            last[epoch] = seq


# --- statuses of one vehicle ------------------------------------------------------------------------
def test_compare_status() -> None:
    assert compare_status(5, 100, 4, 90) == 1
    assert compare_status(4, 90, 5, 100) == -1
    assert compare_status(5, 100, 5, 100) == 0
    assert compare_status(0, 200, 57, 100) == 1  # re-subscribed: sequence 0 again, later timestamp
    assert compare_status(3, 50, 57, 100) == -1


def test_neighbour_filter_relays_and_periodic() -> None:
    f = NeighbourFilter()
    assert f.admit(1, status(seq=5, ts=50), relay=True)
    assert not f.admit(1, status(seq=5, ts=50), relay=True)  # the other link's copy
    assert not f.admit(1, status(seq=5, ts=50), relay=False)  # periodic after the relay: already there
    assert not f.admit(1, status(seq=4, ts=40), relay=False)  # older
    assert f.admit(1, status(seq=5, ts=50, connectionStatus=0), relay=False)  # now reported stale: news
    assert f.admit(1, status(seq=5, ts=50, connectionStatus=0), relay=False)  # periodic refresh
    assert f.admit(1, status(seq=6, ts=60), relay=False)
    assert f.admit(1, status(seq=0, ts=70), relay=True)  # re-subscribed neighbour
    assert f.admit(2, status(seq=0, ts=1), relay=True)
    f.retain([2])
    assert len(f) == 1
    f.reset()
    assert len(f) == 0


def test_an_implausible_jump_ahead_is_refused() -> None:
    f = SequenceFilter(max_rate=1000.0)
    f.check(100, 5, 1, 0.0)
    assert f.check(100, 5 + 10**9, 2, 0.05) is Verdict.IMPLAUSIBLE  # would lock the link out if accepted
    assert f.check(100, 6, 3, 0.05) is Verdict.ACCEPT
    assert f.check(100, 6 + 40, 4, 0.1) is Verdict.ACCEPT  # 50 ms allow up to 52 ticks at 1000 Hz
    assert f.check(100, 46 + 9_000, 5, 10.1) is Verdict.ACCEPT  # a long gap allows a long jump
    assert f.dropped_implausible == 1


def test_a_sequence_that_went_back_and_stays_back_is_followed_again() -> None:
    f = SequenceFilter(resync_after=2.0)
    f.check(100, 10**6, 1, 0.0)  # the very first update had a bad sequence number: nothing to compare with
    t = 0.0
    verdicts = []
    for seq in range(1, 60):
        t += 0.05
        verdicts.append(f.check(100, seq, seq, t))
    assert verdicts[0] is Verdict.OUT_OF_SEQUENCE
    resync = verdicts.index(Verdict.RESYNC)
    assert 2.0 <= (resync + 1) * 0.05 < 2.1  # after resync_after of refusals, not before
    assert set(verdicts[resync + 1 :]) == {Verdict.ACCEPT}
    # a single late predecessor does not trigger it, nor do non-increasing repeats
    g = SequenceFilter(resync_after=0.1)
    g.check(100, 50, 1, 0.0)
    assert [g.check(100, 10, 1, 1.0 + i) for i in range(5)] == [Verdict.OUT_OF_SEQUENCE] * 5
