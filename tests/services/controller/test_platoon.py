"""Virtual platoon membership and order."""

from __future__ import annotations

import pytest

from services.controller.platoon import (
    MemberInfo,
    PlatoonControl,
    VirtualPlatoon,
    cooperation_members,
    has_crossed,
    virtual_platoon_order,
)

EXIT = 7.665


def mi(w: str, p: float, **kw: object) -> MemberInfo:
    return MemberInfo(w, p, length=kw.pop("length", 4.6), ca_exit=EXIT, **kw)  # type: ignore[arg-type]


def test_membership() -> None:
    infos = [
        mi("A", -100.0),
        mi("B", -310.0),  # outside r_cz = 300
        mi("C", -50.0, connected=False),
        mi("D", -200.0, human=True),  # human-driven: a member
        mi("E", -20.0, proximity=290.0),  # proximity given explicitly wins over |p|
        mi("F", -20.0, proximity=305.0),
        mi("G", 13.0),  # rear at 8.4 > 7.665: has left the conflict area
        mi("H", 12.0),  # rear at 7.4: still inside
    ]
    names = [m.whoami for m in cooperation_members(infos, 300.0)]
    assert names == ["A", "D", "E", "H"]
    assert has_crossed(13.0, 4.6, EXIT) and not has_crossed(12.0, 4.6, EXIT)


def test_order_by_distance_along_path() -> None:
    members = [mi("S90", -250.0), mi("FH16", -220.0, length=7.8), mi("XC90", -235.0)]
    assert virtual_platoon_order(members) == ("FH16", "XC90", "S90")
    # ties broken by whoami, deterministic
    assert virtual_platoon_order([mi("b", -10.0), mi("a", -10.0)]) == ("a", "b")


def test_priority_and_forced_order() -> None:
    members = [mi("S90", -250.0), mi("FH16", -220.0), mi("XC90", -235.0)]
    assert virtual_platoon_order(members, PlatoonControl(priority="S90")) == ("S90", "FH16", "XC90")
    assert virtual_platoon_order(members, PlatoonControl(priority="nobody")) == ("FH16", "XC90", "S90")
    forced = PlatoonControl(priority="S90", forced_order=("XC90", "ghost", "FH16"))
    # forced order overrides the priority; unknown names skipped; members not listed follow by distance
    assert virtual_platoon_order(members, forced) == ("XC90", "FH16", "S90")
    with pytest.raises(ValueError):
        virtual_platoon_order([mi("a", -1.0), mi("a", -2.0)])


def test_frozen_order_while_membership_unchanged() -> None:
    vp = VirtualPlatoon(300.0)
    assert vp.update([mi("A", -100.0), mi("B", -110.0)]) == ("A", "B")
    assert vp.changed
    # B overtakes A (e.g. noise or different speeds): the order stays frozen
    assert vp.update([mi("A", -100.0), mi("B", -99.0)]) == ("A", "B")
    assert not vp.changed
    assert vp.rank("B") == 1 and vp.rank("Z") is None


def test_join_inserts_by_distance_and_keeps_others() -> None:
    vp = VirtualPlatoon(300.0)
    vp.update([mi("A", -100.0), mi("B", -110.0)])
    # B is now ahead of A, within the reorder margin: it stays behind it (kept order); a joining vehicle
    # is inserted before the first member that is farther from the centre than itself: C (-290) goes
    # last, D (-120) before C
    order = vp.update([mi("A", -100.0), mi("B", -98.0), mi("C", -290.0)])
    assert order == ("A", "B", "C")
    order = vp.update([mi("A", -99.0), mi("B", -97.0), mi("C", -280.0), mi("D", -120.0)])
    assert order == ("A", "B", "D", "C")


def test_a_member_that_passed_the_one_ahead_by_the_margin_takes_its_place() -> None:
    vp = VirtualPlatoon(300.0, reorder_margin_m=3.0)
    vp.update([mi("A", -100.0), mi("B", -110.0), mi("C", -130.0)])
    assert vp.update([mi("A", -100.0), mi("B", -97.1), mi("C", -130.0)]) == ("A", "B", "C")  # 2.9 m: kept
    assert vp.update([mi("A", -100.0), mi("B", -96.9), mi("C", -130.0)]) == ("B", "A", "C") and vp.changed
    # and stays there as long as A does not pass it by the margin in turn
    assert vp.update([mi("A", -98.0), mi("B", -97.0), mi("C", -130.0)]) == ("B", "A", "C")
    # a vehicle that passed two goes in front of both
    assert vp.update([mi("A", -98.0), mi("B", -97.0), mi("C", -90.0)]) == ("C", "B", "A")
    # control-side info decides alone
    assert vp.update([mi("A", -98.0), mi("B", -50.0), mi("C", -90.0)], PlatoonControl(priority="A"))[0] == "A"
    with pytest.raises(ValueError):
        VirtualPlatoon(300.0, reorder_margin_m=0.0)


def test_two_views_that_froze_opposite_orders_agree_once_one_has_passed() -> None:
    """Two near-equal vehicles, the one behind faster, each first seeing the other at a different moment
    (a deployed-code run at 200 ms and 5 % loss): each put itself first.  Both views agree as soon as the
    faster one is the margin ahead."""
    xc90, s90 = VirtualPlatoon(300.0), VirtualPlatoon(300.0)
    xc90.update([mi("XC90", -238.2)])
    assert xc90.update([mi("XC90", -238.0), mi("S90", -239.0)]) == ("XC90", "S90")  # S90 still behind
    s90.update([mi("S90", -237.5)])
    assert s90.update([mi("S90", -237.5), mi("XC90", -237.9)]) == ("S90", "XC90")  # S90 just ahead
    for t in range(14):  # S90 gains 1.65 m/s: 3.3 m ahead at 2.5 s
        p_x, p_s = -238.0 + 9.7 * t * 0.25, -239.0 + 11.35 * t * 0.25
        a = xc90.update([mi("XC90", p_x), mi("S90", p_s)])
        b = s90.update([mi("S90", p_s), mi("XC90", p_x)])
    assert a == b == ("S90", "XC90")


def test_control_change_recomputes() -> None:
    vp = VirtualPlatoon(300.0)
    vp.update([mi("A", -100.0), mi("B", -110.0)])
    assert vp.update([mi("A", -100.0), mi("B", -110.0)], PlatoonControl(priority="B")) == ("B", "A")
    assert vp.changed
    assert vp.update([mi("A", -90.0), mi("B", -100.0)], PlatoonControl(priority="B")) == ("B", "A")
    assert vp.update([mi("A", -90.0), mi("B", -100.0)], PlatoonControl(forced_order=("A", "B"))) == ("A", "B")
    assert vp.update([mi("A", -90.0), mi("B", -100.0)]) == ("A", "B")


def test_leaves_after_the_conflict_area_and_rejoins_after_leaving_the_zone() -> None:
    vp = VirtualPlatoon(300.0)
    vp.update([mi("A", -10.0, length=7.8), mi("B", -40.0)])
    assert vp.update([mi("A", 15.0, length=7.8), mi("B", -15.0)]) == ("A", "B")  # rear at 7.2: inside
    assert vp.update([mi("A", 15.5, length=7.8), mi("B", -14.5)]) == ("B",)  # rear at 7.7: left
    assert "A" in vp.crossed
    # still inside the zone: does not come back even if its position is reported oddly
    assert vp.update([mi("A", 5.0, length=7.8), mi("B", -10.0)]) == ("B",)
    # leaves the cooperation zone: forgotten; a later approach (next lap) makes it a member again
    vp.update([mi("A", 301.0, length=7.8), mi("B", 50.0)])
    assert "A" not in vp.crossed
    assert vp.update([mi("A", -250.0, length=7.8), mi("B", 60.0)]) == ("A",)


def test_human_driven_is_a_member() -> None:
    vp = VirtualPlatoon(300.0)
    assert vp.update([mi("FH16", -220.0, human=True), mi("XC90", -235.0)]) == ("FH16", "XC90")
    with pytest.raises(ValueError):
        VirtualPlatoon(0.0)
