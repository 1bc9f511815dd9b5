"""The own GNSS track against the wheel speed (services.common.odometry): a fresh fix that is wrong."""

from __future__ import annotations

from services.common.odometry import MIN_SPAN_S, OdometryCheck

FIX_HZ, CAN_HZ = 10.0, 50.0


def drive(
    check: OdometryCheck, t0: float, t1: float, v: float, *, e0: float = 0.0, frozen_after: float | None = None
) -> list[str | None]:
    """Fixes at 10 Hz and wheel speeds at 50 Hz of a vehicle driving east at ``v``; the GNSS track stops at
    ``frozen_after`` (the position repeats with fresh times).  Returns fault() after each fix."""
    verdicts = []
    t, next_fix, frozen_e = t0, t0, None
    while t <= t1 + 1e-9:
        check.on_speed(t, v)
        if t >= next_fix - 1e-9:
            e = e0 + v * (t - t0)
            if frozen_after is not None and t >= frozen_after:
                frozen_e = e if frozen_e is None else frozen_e
                e = frozen_e
            check.on_fix(t, e, 0.0)
            verdicts.append(check.fault())
            next_fix += 1.0 / FIX_HZ
        t += 1.0 / CAN_HZ
    return verdicts


def test_a_track_that_agrees_with_the_wheels_is_never_named() -> None:
    for v in (0.0, 2.0, 10.0, 25.0):
        assert set(drive(OdometryCheck(), 100.0, 110.0, v)) == {None}, v


def test_a_frozen_track_while_the_wheels_turn_is_named_within_a_second() -> None:
    check = OdometryCheck()
    verdicts = drive(check, 100.0, 106.0, 10.0, frozen_after=103.0)
    assert set(verdicts[:30]) == {None}  # before it froze
    first = next(i for i, f in enumerate(verdicts) if f is not None)
    assert 30 < first <= 30 + 10  # within 1 s at 10 Hz
    assert all(f is not None for f in verdicts[first:])  # and it stays named while frozen
    assert "moved 0.0 m" in (verdicts[-1] or "") and "the wheels 20.0 m" in (verdicts[-1] or "")


def test_a_single_jump_is_named_at_once_and_forgotten_when_the_track_is_sane_again() -> None:
    check = OdometryCheck()
    drive(check, 100.0, 102.0, 10.0)
    check.on_speed(102.1, 10.0)
    check.on_fix(102.1, -390.0, 0.0)  # the made-up position at the path's end
    fault = check.fault()
    assert fault is not None and "moved 410.0 m in 0.1 s" in fault
    check.on_speed(102.2, 10.0)
    check.on_fix(102.2, 22.0, 0.0)  # back on the track: the pair still jumps
    assert check.fault() is not None
    verdicts = drive(check, 102.3, 106.0, 10.0, e0=23.0)
    assert verdicts[-1] is None  # two seconds of a sane track: no fault left


def test_no_verdict_without_enough_of_both() -> None:
    check = OdometryCheck()
    check.on_fix(100.0, 0.0, 0.0)
    check.on_fix(100.0 + MIN_SPAN_S / 2, 0.0, 0.0)
    assert check.fault() is None  # no wheel speed at all
    check = OdometryCheck()
    for k in range(30):  # the wheel speed stops coming after 0.2 s (CAN silence): no verdict, not a fault
        t = 100.0 + k / FIX_HZ
        if t < 100.2:
            check.on_speed(t, 10.0)
        check.on_fix(t, 0.0, 0.0)
    assert check.fault() is None


def test_a_long_dropout_leaves_nothing_old_to_compare_and_no_growth() -> None:
    check = OdometryCheck()
    drive(check, 100.0, 101.0, 10.0)
    for k in range(50 * 60):  # a minute of wheel speeds and no fix
        check.on_speed(101.0 + k / CAN_HZ, 10.0)
    assert len(check._speeds) < 10 and not check._fixes
    check.on_fix(161.0, 600.0, 0.0)
    assert check.fault() is None


def test_time_going_back_starts_over() -> None:
    check = OdometryCheck()
    drive(check, 100.0, 103.0, 10.0, frozen_after=101.0)
    assert check.fault() is not None
    drive(check, 50.0, 53.0, 10.0)  # a replay from an earlier time: the old window is gone
    assert check.fault() is None
