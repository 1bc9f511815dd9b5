"""The I/O-free hub on its own: fuzzed frame handler, control validation, token file, stale re-encoding."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from odvd import Envelope, TimeStamp, encode_frame, iter_frames
from services.common.hermes_protocol import CLOSE_PROTOCOL, MAX_LINKS, normalise_name
from services.common.runtime import ConfigError
from services.hermes.auth import TokenTable
from services.hermes.hub import Client, ControlError, Hub, HubLimits
from tests.support.hermes import RecordingTransport

from .helpers import ID_ACK, ID_STATUS, MS, status_frame, subscribe_frame


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def make_hub(**kw: object) -> tuple[Hub, RecordingTransport, Clock]:
    tr = RecordingTransport()
    clock = Clock()
    hub = Hub(tr, mono=clock, wall_us=lambda: int(clock.t * 1e6), server_epoch=42, **kw)  # type: ignore[arg-type]
    return hub, tr, clock


def subscribed(hub: Hub, whoami: str = "XC90", intersection: str = "") -> Client:
    c = Client("vehicle", None, peer="test")
    hub.connect(c)
    hub.on_message(c, subscribe_frame(whoami, intersection=intersection))
    assert c.vehicle is not None
    return c


frames = st.one_of(
    st.binary(max_size=300),
    st.binary(max_size=120).map(lambda b: b"\x0d\xa4" + len(b).to_bytes(3, "little") + b),
    st.binary(max_size=100).map(lambda b: encode_frame(Envelope(ID_STATUS, b, TimeStamp(1, 2), sender_stamp=1))),
    st.tuples(st.integers(0, 2**32 - 1), st.binary(max_size=30)).map(lambda t: status_frame("XC90", t[0]) + t[1]),
    st.text(max_size=50),
)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(frames, min_size=1, max_size=8), st.booleans())
def test_fuzz_frame_handler_never_raises(messages: list[bytes | str], subscribe_first: bool) -> None:
    hub, tr, clock = make_hub(limits=HubLimits(rate_limit=1e6, rate_burst=1e6, malformed_limit=1e9))
    c = subscribed(hub) if subscribe_first else Client("vehicle", None)
    if not subscribe_first:
        hub.connect(c)
    for m in messages:
        hub.on_message(c, m)
        clock.t += 0.01
        hub.tick()
    hub.disconnect(c)
    assert not hub.vehicles and hub.counters["handler_errors"] == 0
    for _client, msg in tr.sent:  # whatever came in, what goes out is well-formed
        if isinstance(msg, bytes):
            assert list(iter_frames(msg))


def test_first_frame_rules_and_ack() -> None:
    hub, tr, _ = make_hub()
    c = Client("vehicle", None)
    hub.connect(c)
    hub.on_message(c, status_frame("XC90", 0))
    ((client, code, reason),) = tr.closed
    assert code == CLOSE_PROTOCOL and "cic.Subscribe" in reason
    env = next(iter_frames(tr.sent[0][1]))  # type: ignore[arg-type]
    assert env.data_type == ID_ACK and not MS.unpack(env).accepted
    hub.on_message(c, subscribe_frame("XC90"))  # a closing client is ignored
    assert not hub.vehicles


def test_stale_status_is_re_encoded_with_connection_status_zero() -> None:
    hub, tr, clock = make_hub(stale_ms=100)
    c = subscribed(hub)
    hub.on_message(c, status_frame("XC90", 0, speedLongitudinal=4.0))
    tr.sent.clear()
    hub.tick()
    fresh = list(iter_frames(tr.sent[-1][1]))  # type: ignore[arg-type]
    clock.t += 0.2
    hub.tick()
    stale = list(iter_frames(tr.sent[-1][1]))  # type: ignore[arg-type]
    tu_f, tu_s = MS.unpack(fresh[0]), MS.unpack(stale[0])
    assert (tu_f.connectedNodes, tu_s.connectedNodes) == (1, 0)
    assert (tu_f.vehicleCount, tu_s.vehicleCount) == (1, 1)
    s_f, s_s = MS.unpack(fresh[1]), MS.unpack(stale[1])
    assert (s_f.connectionStatus, s_s.connectionStatus) == (1, 0)
    s_f.connectionStatus = 0
    assert s_f == s_s  # nothing else changed
    assert stale[1].sender_stamp == fresh[1].sender_stamp == c.vehicle.node_id  # type: ignore[union-attr]
    assert (tu_f.globalSequence, tu_s.globalSequence) == (0, 1)


def test_set_control_validation() -> None:
    hub, _, _ = make_hub()
    assert hub.set_control({"priorityVehicle": "S90"}) == {
        "intersection": "default",
        "priorityVehicle": "S90",
        "forcedOrder": [],
    }
    assert hub.set_control({"intersection": "a", "forcedOrder": ["X", "Y"]})["forcedOrder"] == ["X", "Y"]
    assert hub.set_control({"intersection": "a", "priorityVehicle": None, "forcedOrder": None})["forcedOrder"] == []
    assert "a" not in hub.controls  # cleared
    for bad in (
        "x",
        [],
        {"forcedOrder": ["a,b"]},
        {"priorityVehicle": "a b"},
        {"forcedOrder": ["x"] * 300},
        {"intersection": 3},
    ):
        with pytest.raises(ControlError):
            hub.set_control(bad)


def test_names() -> None:
    for good in ("XC90", "astazero-1", "Å1", "x" * 64, "トラック"):
        assert normalise_name(good) == good
    # NFC: a decomposed Å is the same name as the composed one
    assert normalise_name("A\u030a1") == "Å1"
    # controls, invisible and bidirectional format characters, every kind of space, commas, too long
    for bad in (
        "",
        "a b",
        "a,b",
        "x" * 65,
        "tab\t",
        "nl\n",
        "\x00",
        "XC90\u200b",
        "\u202eXC90",
        "\ufeffXC90",
        "XC\u009b90",
        "a\u00a0b",
        "a\u2028b",
        "a\u2029b",
        "a\u3000b",
        5,
        None,
    ):
        assert normalise_name(bad) is None, repr(bad)  # type: ignore[arg-type]


def test_token_file_errors(tmp_path: Path) -> None:
    cases = {
        "not: [a, list": "invalid YAML",
        "tokens: 3": "tokens",
        "tokens: [{token: a, role: root}]": "role",
        "tokens: [{token: a, role: vehicle}]": "whoami",
        "tokens: [{token: a, role: monitor, whoami: X}]": "whoami",
        "tokens: [{token: a, role: monitor}, {token: a, role: operator}]": "twice",
        "tokens: [{token: '', role: monitor}]": "token",
        "tokens: []\nextra: 1": "unknown",
    }
    for text, word in cases.items():
        p = tmp_path / "auth.yaml"
        p.write_text(text)
        with pytest.raises(ConfigError, match=word):
            TokenTable.load(p)
    with pytest.raises(ConfigError, match="cannot read"):
        TokenTable.load(tmp_path / "missing.yaml")
    t = TokenTable.from_dict(
        {"tokens": [{"token": "v", "role": "vehicle", "whoami": "XC90"}, {"token": "o", "role": "operator"}]}
    )
    assert t.allows_vehicle("v", "XC90") and not t.allows_vehicle("v", "S90") and not t.allows_vehicle(None, "XC90")
    assert t.allows_monitor("o") and t.allows_operator("o") and not t.allows_operator("v")
    assert not t.allows_monitor("x" * 5000)
    open_ = TokenTable.open()
    assert open_.allows_vehicle(None, "any") and open_.allows_operator(None)


def test_a_field_given_twice_is_read_first_value_wins_as_libcluon_does() -> None:
    hub, tr, _ = make_hub()
    c = subscribed(hub, "S90")
    payload = MS.encode(MS.new("cic.VehicleStatus", whoami="XC90", localSequence=1)) + b"\x0a\x03S90"
    assert MS.decode("cic.VehicleStatus", payload).whoami == "XC90"  # what every libcluon peer would read
    hub.on_message(c, encode_frame(Envelope(ID_STATUS, payload, TimeStamp(1, 0), sender_stamp=0)))
    assert hub.counters["dropped_spoofed"] == 1 and hub.counters["statuses_accepted"] == 0
    env = encode_frame(Envelope(ID_STATUS, MS.encode(MS.new("cic.VehicleStatus", whoami="S90")), sender_stamp=0))
    twice = env[5:] + b"\x30\x09"  # senderStamp twice: the Envelope is decoded first-wins as well
    hub.on_message(c, b"\x0d\xa4" + len(twice).to_bytes(3, "little") + twice)
    assert hub.counters["statuses_accepted"] == 1


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["open", "close"]), st.integers(0, 2), st.integers(0, 5)), max_size=30))
def test_links_joining_and_leaving_keep_the_groups_consistent(ops: list[tuple[str, int, int]]) -> None:
    """Whatever order links of three vehicles open and close in, each group's clients are its members' links in
    member order, a vehicle is subscribed exactly while it has a link, and it has at most MAX_LINKS of them."""
    hub, tr, clock = make_hub()
    names = ("XC90", "S90", "FH16")
    open_links: list[Client] = []
    for op, who, pick in ops:
        clock.t += 0.01
        if op == "open":
            c = Client("vehicle", None, peer="test")
            hub.connect(c)
            hub.on_message(c, subscribe_frame(names[who], intersection="g", link_session=7 + (pick == 5)))
            if c.vehicle is not None:
                open_links.append(c)
            else:
                hub.disconnect(c)  # the transport closes a refused link
        elif open_links:
            c = open_links.pop(pick % len(open_links))
            hub.disconnect(c, 1000, "")
        g = hub.groups.get("g")
        members = g.members if g is not None else []
        assert (g.clients if g is not None else []) == [link for v in members for link in v.links]
        assert sorted(hub.vehicles) == sorted(v.whoami for v in members)
        assert sorted(map(id, open_links)) == sorted(id(link) for v in members for link in v.links)
        assert all(1 <= len(v.links) <= MAX_LINKS for v in members)
        assert all(link.vehicle is v for v in members for link in v.links)
    hub.tick()
    per_link = [c for c, m in tr.sent if isinstance(m, bytes) and next(iter_frames(m)).data_type != ID_ACK]
    assert sorted(map(id, per_link)) == sorted(map(id, open_links))  # one update per open link


def test_a_closed_vehicle_leaves_at_once_not_when_its_tcp_connection_ends() -> None:
    """The closing handshake may take the close timeout: meanwhile the closed vehicle is in no one's update,
    and its whoami may subscribe again (a reconnect is not refused as a duplicate)."""
    hub, tr, _ = make_hub(limits=HubLimits(malformed_limit=2, malformed_leak=0.0))
    other = subscribed(hub, "S90", "g")
    bad = subscribed(hub, "XC90", "g")
    hub.on_message(other, status_frame("S90", 1))
    hub.on_message(bad, status_frame("XC90", 1))
    for _ in range(3):
        hub.on_message(bad, b"junk")  # persistent malformed frames: 4400
    assert [code for _c, code, _r in tr.closed] == [CLOSE_PROTOCOL]
    assert "XC90" not in hub.vehicles and bad in hub.clients  # left, though its connection is still there
    tr.sent.clear()
    hub.tick()
    ((client, update),) = [(c, m) for c, m in tr.sent if c is other]
    assert isinstance(update, bytes)
    assert [MS.unpack(e).whoami for e in list(iter_frames(update))[1:]] == ["S90"]
    again = subscribed(hub, "XC90", "g")  # accepted: it is not connected any more
    hub.disconnect(bad, CLOSE_PROTOCOL)  # the old connection's end changes nothing
    assert hub.vehicles["XC90"].client is again and len(hub.clients) == 2


def test_a_budget_close_is_counted_once_and_the_vehicle_leaves() -> None:
    hub, _tr, _ = make_hub()
    c = subscribed(hub, "XC90")
    hub.budget_exceeded(c, "ping")
    hub.budget_exceeded(c, "ping")
    assert hub.counters["closed_budget"] == 1 and "XC90" not in hub.vehicles
