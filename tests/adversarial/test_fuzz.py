"""A bounded fuzz run of every decoder and of the two protocol cores (issue 12, item 6): 100k inputs each.

Structure-aware mutations of valid samples (repeated fields, wrong wire types, over-long and overflowing
varints, lengths that lie, text that is not UTF-8, huge unknown fields, bit flips, truncation, insertion,
splices) and random bytes, from a fixed seed, so a failure is the same on every run.  For each target:

* only the exceptions its module documents are raised (none, for the ones that count and drop);
* no input takes 50 ms of CPU time;
* the valid traffic interleaved with the hostile inputs is still decoded, delivered or replayed.

``FUZZ_INPUTS`` (environment) changes the number of inputs, ``FUZZ_SEED`` the seed;
``benchmarks/bench_fuzz.py`` runs the same targets at 10^6 inputs and prints the rates.
"""

from __future__ import annotations

import os
import time
from collections import Counter

import pytest

from tests.adversarial.targets import TARGETS, FuzzResult, Target, run_target

INPUTS = int(os.environ.get("FUZZ_INPUTS", "100000"))
SEED = int(os.environ.get("FUZZ_SEED", "20261215"))
SLOW_S = 0.050

_results: dict[str, FuzzResult] = {}


def result(name: str) -> FuzzResult:
    """The run of one target (once per session: the tests below read different properties of it)."""
    r = _results.get(name)
    if r is None:
        r = _results[name] = run_target(TARGETS[name](SEED), INPUTS, slow_s=SLOW_S)
    return r


def _report(r: FuzzResult) -> str:
    return (
        f"{r.name}: {r.inputs} inputs, {r.rate:.0f}/s, max {r.max_s * 1e3:.2f} ms CPU ({r.max_kind}), "
        f"exceptions {dict(r.exceptions)}, stats {r.stats}"
    )


@pytest.mark.parametrize("name", list(TARGETS))
def test_only_documented_exceptions_and_no_slow_input(name: str) -> None:
    r = result(name)
    print(_report(r))
    assert r.inputs == INPUTS
    assert not r.failures, "\n".join(r.failures)
    assert r.max_s < SLOW_S, "\n".join(r.slow)
    assert r.stats.get("handler_errors", 0) == 0


@pytest.mark.parametrize("name", list(TARGETS))
def test_valid_traffic_is_never_lost(name: str) -> None:
    r = result(name)
    assert r.valid >= INPUTS // 10
    assert not r.lost, f"{len(r.lost)} of {r.valid} valid inputs lost:\n" + "\n".join(r.lost)


@pytest.mark.parametrize("name", ["message_frame", "payloads"])
def test_decoded_string_fields_are_text(name: str) -> None:
    """A string field that is not UTF-8 is a FrameError, never ``bytes`` where ``str`` is declared (issue 12,
    item 5: the hub then raised TypeError and hung 5 s before 4400)."""
    r = result(name)
    assert r.stats["string_fields_not_text"] == 0


@pytest.mark.parametrize("name", ["comm_5g", "comm_5g_neighbour"])
def test_comm_5g_puts_only_sendable_envelopes_on_the_lan(name: str) -> None:
    """Whatever Hermes sends, every Envelope comm_5g puts on the LAN fits an OD4 frame (issue 12, item 1: one
    that did not aborted the replay of the whole update)."""
    r = result(name)
    assert r.stats["lan_envelopes_too_big"] == 0


def test_the_hub_closes_the_hostile_links_it_should() -> None:
    """The hostile links are closed with the protocol's code (4400) and counted, never with anything else."""
    r = result("hub")
    closes = {k: v for k, v in r.stats.items() if k.startswith("close_")}
    assert closes.get("close_4400", 0) > 0
    assert set(closes) <= {"close_4400", "close_4429", "close_4409", "close_1009", "close_4430"}, closes


def test_the_mutations_reach_every_layer() -> None:
    """The inputs are not all refused at the first check: each decoder also sees inputs it accepts."""
    env = result("envelope")
    assert env.exceptions["FrameError"] < 0.9 * env.inputs
    frames = result("message_frame")
    assert frames.exceptions["PayloadError"] > 0
    nmea = result("nmea").stats
    assert nmea["invalid_fields"] > 0 and nmea["no_fix"] > 0 and nmea["bad_checksum"] > 0
    hub = result("hub").stats
    assert hub["dropped_spoofed"] > 0 and hub["dropped_out_of_sequence"] > 0 and hub["dropped_malformed"] > 0
    comm = result("comm_5g").stats
    assert comm["updates_replayed"] > INPUTS // 10 and comm["dropped_malformed"] > 0
    for name in TARGETS:
        r = result(name)
        kinds = set(r.kinds)
        assert {"bitflip", "truncate", "random"} <= kinds, (name, kinds)


class _Burner(Target):
    """Inputs 0..n: input ``slow`` burns 60 ms of CPU every time it is fed, input ``once`` only the first."""

    name = "burner"

    def __init__(self, slow: int, once: int) -> None:
        super().__init__(0)
        self.i = -1
        self.slow, self.once = slow, once
        self.fed: Counter[int] = Counter()

    def next_input(self) -> tuple[str, int]:
        self.i += 1
        return "n", self.i

    def feed(self, data: int) -> None:
        self.fed[data] += 1
        if data == self.slow or (data == self.once and self.fed[data] == 1):
            end = time.thread_time() + 0.060
            while time.thread_time() < end:
                pass


def test_an_input_slow_every_time_is_found_and_a_one_off_stall_is_not() -> None:
    """The harness' own rule: the stall of a vCPU the host took away is not a finding, a slow decoder is."""
    r = run_target(_Burner(slow=-1, once=7), 50, slow_s=SLOW_S)
    assert r.max_s < SLOW_S and not r.slow, r.slow
    r = run_target(_Burner(slow=7, once=-1), 50, slow_s=SLOW_S)
    assert r.max_s >= SLOW_S and len(r.slow) == 1 and r.slow[0].startswith("n: 6"), r.slow
