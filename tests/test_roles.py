"""Operator and observers: one operator at a time, wrong tokens limited by address, the
pass that keeps the operator over a reload, the stop notifications. (That only the
operator's browser gets the E-STOP, and that it stops the bench: test_console_e2e.py.)"""

from __future__ import annotations

import pytest

from app.console.access.roles import MAX_ATTEMPTS, Roles, new_token


def test_one_operator_at_a_time_and_wrong_tokens_lock_a_browser():
    token = new_token()
    roles = Roles(token)
    assert roles.login(1, "nope").startswith("wrong token")
    assert roles.login(1, f" {token} ") == "operator"  # pasted with spaces
    assert roles.is_operator(1) and not roles.is_operator(2)
    assert "another browser is the operator" in roles.login(2, token)
    assert roles.leave(1) and roles.operator is None
    assert roles.login(2, token) == "operator"
    for _ in range(MAX_ATTEMPTS):
        roles.login(3, "guess")
    assert roles.login(3, token).startswith("locked")  # even the right one, once locked
    with pytest.raises(ValueError, match="at least 12"):
        Roles("short")


def test_a_pass_makes_the_reloaded_browser_the_operator_once_and_not_for_ever():
    from app.console.access import roles as r

    now = [0.0]
    token = new_token()
    roles = Roles(token, clock=lambda: now[0])
    with pytest.raises(ValueError, match="not the operator"):
        roles.issue_pass(1)
    assert roles.login(1, token) == "operator"
    first = roles.issue_pass(1)
    assert len(first) >= 43  # 256 random bits
    # a reload: the new socket may come before the old one is seen leaving
    assert roles.resume(2, first) == "busy"
    assert roles.leave(1)
    forged = ("A" if first[0] != "A" else "B") + first[1:]
    assert roles.resume(2, forged).startswith("this browser's operator pass")
    assert roles.resume(2, first) == "operator" and roles.is_operator(2)
    assert roles.resume(3, first).startswith("this browser's operator pass")  # used up
    second = roles.issue_pass(2)
    # a long absence ends it; the token still works
    roles.leave(2)
    now[0] += r.PASS_GRACE_S + 1.0
    assert "more than 10 min ago" in roles.resume(3, second)
    assert roles.resume(3, second).startswith("this browser's operator pass")
    assert roles.login(3, token) == "operator"
    # a new token voids the pass of the operator in office
    third = roles.issue_pass(3)
    roles.leave(3)
    roles.set_token(new_token())
    assert roles.resume(4, third).startswith("this browser's operator pass")


def test_stop_notifications_expire_are_capped_and_close_on_recovery():
    from app.console.page.toasts import ALARM_TOAST_S, MAX_PER_BROWSER, AlarmToasts

    class Note:
        def __init__(self, log: list) -> None:
            self.log = log

        def remove(self) -> None:
            self.log.append(self)

    class Client:
        def __init__(self, client_id: int) -> None:
            self.client_id, self.removed, self.shown = client_id, [], []

        def add_notification(self, title, body, *, color, auto_close_seconds):
            assert color == "red" and auto_close_seconds == ALARM_TOAST_S
            note = Note(self.removed)
            self.shown.append(note)
            return note

    toasts = AlarmToasts()
    a, b = Client(1), Client(2)
    for _ in range(MAX_PER_BROWSER + 2):
        toasts.show(a, "E-stop", "stopped")
    toasts.show(b, "Job 3 stopped", "E-stop")
    assert a.removed == a.shown[:2] and toasts.count(1) == MAX_PER_BROWSER
    toasts.clear()
    assert a.removed == a.shown and b.removed == b.shown
    assert toasts.count(1) == toasts.count(2) == 0


def test_the_login_limiter_keys_backs_off_trusts_and_forgets():
    from app.console.access import roles as r

    now = [0.0]
    limiter = r.LoginLimiter(clock=lambda: now[0])
    # an IPv6 host is counted by its /64: changing the rest does not help it
    for k in range(r.MAX_ATTEMPTS):
        limiter.failed(f"2001:db8::{k + 1}")
    assert limiter.wait_s("2001:db8::ffff") == (r.FIRST_LOCK_S, "address")
    assert limiter.wait_s("2001:db8:0:1::1") == (0.0, "")  # another /64
    assert limiter.failures("::ffff:10.0.0.1") == limiter.failures("10.0.0.1") == 0
    # back-off doubles up to the longest lock, without overflowing however long it goes
    locks = [limiter.failed("10.0.0.1") for _ in range(r.MAX_ATTEMPTS + 2000)]
    assert locks[: r.MAX_ATTEMPTS - 1] == [0.0] * (r.MAX_ATTEMPTS - 1)
    assert locks[r.MAX_ATTEMPTS - 1 : r.MAX_ATTEMPTS + 2] == [30.0, 60.0, 120.0]
    assert locks[-1] == r.LONGEST_LOCK_S
    assert limiter.failures("::ffff:10.0.0.1") == limiter.failures("10.0.0.1") > 2000
    # 2000 failures in this minute: an address that guessed once is held back by the
    # limit for all addresses; one that never guessed, or that the right token came
    # from, is not (so guessers cannot lock the operator out)
    limiter.failed("10.0.0.4")
    assert limiter.wait_s("10.0.0.4")[1] == "everyone"
    assert limiter.wait_s("10.0.0.3") == (0.0, "")
    limiter.succeeded("10.0.0.2")
    assert limiter.wait_s("10.0.0.2") == (0.0, "")
    # a day without wrong tokens forgets an address's count
    now[0] += r.FORGET_AFTER_S + 1.0
    assert limiter.failures("10.0.0.1") == 0
    assert limiter.failed("10.0.0.1") == 0.0  # counting starts again
    # and the limiter forgets the stalest addresses past its size
    for k in range(r.MAX_ADDRESSES + 1):
        now[0] += 0.001
        limiter.failed(f"10.{k // 65536}.{k // 256 % 256}.{k % 256}")
    assert len(limiter._failures) <= r.MAX_ADDRESSES
