"""Login throttling (issue 13 item 7): no lock-out of the real user, growing delays per
(account, source), known clients, successful logins free, caps per source and per account, a
restart that forgives nothing.

Clients at other addresses are TestClients with their own ``client`` address on the same app
(no lifespan of their own); every answer is checked, never only the last one.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from server.core.ratelimit import LoginThrottle, ThrottledError, ThrottlePolicy
from tests.server.conftest import PASSWORD, Api, make_settings

LOGIN = "/api/v1/auth/login"


def _client(api: Api, address: str) -> TestClient:
    return TestClient(api.client.app, client=(address, 40000))


def _login(client: TestClient, name: str, password: str = PASSWORD) -> Any:
    return client.post(LOGIN, json={"username": name, "password": password})


def _guess(client: TestClient, name: str, times: int) -> list[int]:
    return [_login(client, name, "wrong-password-x").status_code for _ in range(times)]


def _slow(api: Api) -> None:
    """Delays of 10 min from the first: a stalled test machine cannot outwait one."""
    api.services.limiter = LoginThrottle(ThrottlePolicy(free_failures=3, delay_base_s=600.0))


def test_guesses_from_one_address_do_not_keep_the_user_out_from_another(api: Api) -> None:
    _slow(api)
    user = api.user("clinician")
    attacker = _client(api, "10.0.0.66")
    # The 3 free failures, the first delayed one, then the attacker's pair waits...
    assert _guess(attacker, user.username, 20) == [401] * 4 + [429] * 16
    r = _login(_client(api, "10.0.0.7"), user.username)  # ...the clinician at the station is not
    assert r.status_code == 200, r.text
    # The token route (scripts) is throttled by the same rules.
    r = _client(api, "10.0.0.8").post(
        "/api/v1/auth/token", data={"username": user.username, "password": PASSWORD}
    )
    assert r.status_code == 200, r.text


def test_a_known_client_logs_in_from_the_attackers_own_address(api: Api) -> None:
    _slow(api)
    user = api.user("clinician")
    station = _client(api, "10.0.0.5")
    r = _login(station, user.username)
    assert r.status_code == 200
    cookie = next(c for c in r.headers.get_list("set-cookie") if c.startswith("limpact_device_"))
    assert "httponly" in cookie.lower() and "samesite=strict" in cookie.lower()
    assert "path=/api/v1/auth" in cookie.lower()
    attacker = _client(api, "10.0.0.5")  # the same address (the same ward network, NAT)
    assert _guess(attacker, user.username, 12) == [401] * 4 + [429] * 8
    # A forged device cookie does not make the attacker known.
    name = cookie.split("=", 1)[0]
    attacker.cookies.set(name, "forged.0123456789abcdef0123456789abcdef", path="/api/v1/auth")
    assert _login(attacker, user.username).status_code == 429
    # The clinician's browser is known: the right password is not refused.
    assert _login(station, user.username).status_code == 200
    # The device cookie vouches for its own account only.
    other = api.user("viewer")
    _guess(attacker, other.username, 12)
    assert _login(station, other.username).status_code == 429


def test_delays_grow_per_pair_with_retry_after_and_no_wait_on_the_server(api: Api) -> None:
    now = [1000.0]
    api.services.limiter = LoginThrottle(
        ThrottlePolicy(free_failures=3, delay_base_s=1.0, delay_max_s=60.0),
        clock=lambda: now[0],
    )
    user = api.user("operator")
    client = _client(api, "10.0.1.1")
    assert _guess(client, user.username, 3) == [401, 401, 401]  # free
    retry_after = []
    for _ in range(8):
        assert _guess(client, user.username, 1) == [401]
        t0 = time.perf_counter()
        r = _login(client, user.username)
        answered_s = time.perf_counter() - t0
        assert r.status_code == 429
        assert answered_s < 2.0  # answered, not slept on (a loaded machine: generous)
        assert "try again in" in r.json()["detail"] and "UTC" in r.json()["detail"]
        retry_after.append(int(r.headers["retry-after"]))
        now[0] += retry_after[-1]  # wait as told
    assert retry_after == [1, 2, 4, 8, 16, 32, 60, 60]
    # Waiting as told, the right password gets in, and the pair starts afresh.
    assert _login(client, user.username).status_code == 200
    assert _guess(client, user.username, 3) == [401, 401, 401]


def test_successful_logins_do_not_count_against_the_address(tmp_path: Path, db_url: str) -> None:
    """Everyone behind one address (a ward's NAT, the station PC) logs in as often as they
    need: before, 20 logins (successful ones too) from one address in 5 minutes filled it."""
    settings = make_settings(tmp_path / "data", db_url, login_failures_per_source=30)
    app = create_app(settings, monitor=False, migrate=False)
    try:
        api = Api(client=TestClient(app), services=app.state.services)
        users = [api.user("viewer") for _ in range(5)]
        codes = [_login(api.client, users[i % 5].username).status_code for i in range(40)]
        assert codes == [200] * 40
    finally:
        app.state.services.db.close()


def test_one_address_cannot_spray_many_accounts(tmp_path: Path, db_url: str) -> None:
    settings = make_settings(tmp_path / "data", db_url, login_failures_per_source=10)
    app = create_app(settings, monitor=False, migrate=False)
    try:
        api = Api(client=TestClient(app), services=app.state.services)
        user = api.user("clinician")
        sprayer = _client(api, "10.0.2.2")
        codes = [_guess(sprayer, f"user-{i}", 1)[0] for i in range(10)]
        assert codes == [401] * 10  # one guess per account: no pair is slowed down
        r = _login(sprayer, f"user-{99}", "wrong-password-x")
        assert r.status_code == 429 and "from this address" in r.json()["detail"]
        assert _login(sprayer, user.username).status_code == 429  # the address is held
        assert _login(_client(api, "10.0.2.3"), user.username).status_code == 200
    finally:
        app.state.services.db.close()


def test_many_addresses_hold_unknown_clients_of_the_account_not_known_ones(
    tmp_path: Path, db_url: str
) -> None:
    settings = make_settings(tmp_path / "data", db_url, login_failures_per_account=6)
    app = create_app(settings, monitor=False, migrate=False)
    try:
        api = Api(client=TestClient(app), services=app.state.services)
        user = api.user("clinician")
        known = _client(api, "10.0.3.1")
        assert _login(known, user.username).status_code == 200
        for i in range(3):  # a botnet: 2 guesses per address, below the pair's free failures
            assert _guess(_client(api, f"10.0.4.{i}"), user.username, 2) == [401, 401]
        r = _login(_client(api, "10.0.5.1"), user.username)
        assert r.status_code == 429 and "not logged in to it before" in r.json()["detail"]
        assert _login(known, user.username).status_code == 200
    finally:
        app.state.services.db.close()


def test_a_restart_forgives_no_failed_login(tmp_path: Path, db_url: str) -> None:
    """The throttle is rebuilt from the audit trail (every failure and login is there)."""
    settings = make_settings(tmp_path / "data", db_url, login_delay_base_s=600.0)
    app = create_app(settings, monitor=False, migrate=False)
    api = Api(client=TestClient(app), services=app.state.services)
    user = api.user("clinician")
    known = _client(api, "10.0.6.1")
    assert _login(known, user.username).status_code == 200
    attacker = _client(api, "10.0.6.2")
    assert _guess(attacker, user.username, 4) == [401] * 4
    assert _login(attacker, user.username).status_code == 429
    device_cookies = dict(known.cookies)
    app.state.services.db.close()

    app = create_app(settings, monitor=False, migrate=False)  # a new process's services
    try:
        attacker = TestClient(app, client=("10.0.6.2", 40000))
        r = _login(attacker, user.username)
        assert r.status_code == 429, r.text
        assert 500 < int(r.headers["retry-after"]) <= 600
        known = TestClient(app, client=("10.0.6.2", 40001), cookies=device_cookies)
        assert _login(known, user.username).status_code == 200  # known, even from there
    finally:
        app.state.services.db.close()


def test_a_burst_of_parallel_guesses_is_counted_before_it_is_checked() -> None:
    """Each attempt counts as a failure from the moment it is admitted, so parallel guesses of
    one pair cannot all slip through before the first failure is recorded."""
    throttle = LoginThrottle(ThrottlePolicy(free_failures=3))
    admitted: list[int] = []
    start = threading.Barrier(40)

    def guess() -> None:
        start.wait()
        try:
            throttle.begin(account="clinician", source="10.9.9.9")
            admitted.append(1)
        except ThrottledError:
            pass

    threads = [threading.Thread(target=guess) for _ in range(40)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=10)
    assert len(admitted) == 4  # 3 free and the first delayed one


def test_tables_stay_bounded_and_old_failures_are_forgotten() -> None:
    now = [0.0]
    throttle = LoginThrottle(
        ThrottlePolicy(free_failures=0, forget_after_s=100.0, max_entries=50),
        clock=lambda: now[0],
    )
    for i in range(500):
        throttle.begin(account=f"a{i}", source=f"s{i}")
    assert len(throttle._pairs) == 50 and len(throttle._source) == 50
    throttle.begin(account="x", source="y")
    with pytest.raises(ThrottledError) as exc:
        throttle.begin(account="x", source="y")
    assert exc.value.retry_after_s == 1 and exc.value.limit == "pair"
    now[0] += 101.0
    throttle.begin(account="x", source="y")  # forgotten: free again
