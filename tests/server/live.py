"""A real ``limpact serve`` (with its simulated controller) for fault tests and benchmarks.

:class:`LiveServer` starts ``python -m server serve`` on a free loopback port in a data
directory of its own, with a clinician account, and can kill it (``SIGKILL``, for real) and
start it again on the same data. :func:`ready_session` makes a session a trial may start in
(patient, fit, don checklist). Every wait is bounded.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import httpx

ROOT = Path(__file__).resolve().parents[2]

PATIENT: dict[str, Any] = {
    "birth_year": 1960,
    "sex": "female",
    "body_mass_kg": 70.0,
    "height_m": 1.7,
    "affected_side": "left",
    "diagnosis": "ischaemic stroke",
}
FIT: dict[str, Any] = {
    "upper_arm_length_mm": 300,
    "forearm_length_mm": 240,
    "upper_arm_circumference_mm": 100,
    "forearm_circumference_mm": 80,
    "weight_support_fraction": 0.5,
}


def prbs_protocol(name: str, seconds: float, amplitude_nm: float = 3.0) -> dict[str, Any]:
    """An elbow torque PRBS protocol of about ``seconds`` (10-bit, 4 ms bits, periods)."""
    period_s = 1023 * 0.004
    periods = max(1, round((seconds - 1.0) / period_s))
    return {
        "name": name,
        "blocks": [
            {
                "kind": "torque_prbs",
                "joints": ["q4"],
                "amplitude_nm": amplitude_nm,
                "prbs_bits": 10,
                "bit_period_s": 0.004,
                "periods": periods,
            }
        ],
    }


def stretch_protocol(name: str, seconds: float) -> dict[str, Any]:
    """An elbow ramp-and-hold position protocol of about ``seconds``: it starts with the move
    from wherever the arm is to its start pose, so back-to-back trials keep the arm in range."""
    rep_s = 2 * 20.0 / 60.0 + 0.5 + 0.5
    return {
        "name": name,
        "blocks": [
            {
                "kind": "ramp_and_hold",
                "joints": ["q4"],
                "amplitude_deg": 20.0,
                "velocity_deg_s": 60.0,
                "hold_s": 0.5,
                "rest_after_s": 0.5,
                "repetitions": max(1, round((seconds - 1.0) / rep_s)),
            }
        ],
        "start_pose_deg": [20.0, 20.0, 0.0, 80.0],
    }


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(cond: Callable[[], Any], timeout_s: float, what: str) -> Any:
    """Poll ``cond`` until it returns something true; raise after ``timeout_s``."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        with contextlib.suppress(httpx.HTTPError, KeyError, ValueError):
            got = cond()
            if got:
                return got
        time.sleep(0.05)
    raise TimeoutError(f"timed out after {timeout_s:g} s waiting for {what}")


class ServerExitedError(RuntimeError):
    """The server exited before it answered (a refusal at start-up): its code and log."""

    def __init__(self, code: int, log: str) -> None:
        super().__init__(f"the server exited with code {code}: {log[-2000:]}")
        self.code = code
        self.log = log


class LiveServer:
    """``limpact serve`` in ``work`` (see the module docstring)."""

    def __init__(
        self,
        work: Path,
        *,
        station: str | None = None,
        realtime: bool = True,
        overrun_streak: int | None = None,
        heartbeat_timeout_s: float | None = None,
        database_url: str | None = None,
        secret_key: str | None = None,
        controller: bool = True,
    ) -> None:
        self.work = Path(work)
        self.work.mkdir(parents=True, exist_ok=True)
        self.data = self.work / "data"
        self.station = station or f"live{secrets.token_hex(4)}"
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}/api/v1"
        self.password = secrets.token_urlsafe(15)
        self.realtime = realtime
        self.overrun_streak = overrun_streak  # the sim controller's (None: the default, 20)
        self.heartbeat_timeout_s = heartbeat_timeout_s  # likewise (None: the default, 0.1 s)
        (self.work / "pw").write_text(self.password + "\n")
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("LIMPACT_")}
        # Several servers on one database (stations of one installation): each its own account,
        # the installation's key passed to all of them.
        self.database_url = database_url
        self.controller = controller
        self.username = "live" if database_url is None else f"live-{self.station}"
        if database_url is not None:
            self.env["LIMPACT_DATABASE_URL"] = database_url
        if secret_key is not None:
            self.env["LIMPACT_SECRET_KEY"] = secret_key
        self.proc: subprocess.Popen[bytes] | None = None
        self.served = False  # it answered once (a server refused at start-up never did)
        self._log: IO[bytes] | None = None
        self.client: httpx.Client | None = None
        pw = str(self.work / "pw")
        self._server("user", "add", self.username, "--role", "clinician", "--password-file", pw)

    def add_user(self, username: str, role: str, password: str | None = None) -> str:
        """Add an account with ``role`` (the server's CLI, as an admin would); its password."""
        password = password or secrets.token_urlsafe(15)
        pw = self.work / f"pw-{username}"
        pw.write_text(password + "\n")
        self._server("user", "add", username, "--role", role, "--password-file", str(pw))
        return password

    def _server(self, *args: str) -> None:
        done = subprocess.run(
            [sys.executable, "-m", "server", *args, "--data-dir", str(self.data)],
            cwd=ROOT,
            env=self.env,
            capture_output=True,
            timeout=120,
        )
        if done.returncode != 0:  # say why, not only that it failed
            raise AssertionError(
                f"`server {' '.join(args[:2])}` exited {done.returncode}: "
                f"{done.stderr.decode(errors='replace')[-2000:]}"
            )

    # ---- lifetime --------------------------------------------------------------------------
    def start(self, timeout_s: float = 60.0) -> LiveServer:
        """Start the server; wait until it answers and its controller is alive."""
        cmd = [
            sys.executable, "-m", "server", "serve", "--data-dir", str(self.data),
            "--port", str(self.port), "--station", self.station,
        ]  # fmt: skip
        if not self.controller:
            cmd.append("--no-controller")
        extra = []
        if not self.realtime:  # as in production unless asked: SCHED_FIFO, pinned, mlockall
            extra.append("--no-realtime")
        if self.overrun_streak is not None:
            extra += ["--sim-overrun-streak", str(self.overrun_streak)]
        if self.heartbeat_timeout_s is not None:
            extra += ["--sim-heartbeat-timeout", str(self.heartbeat_timeout_s)]
        if extra:
            cmd += [
                "--controller-command",
                "{python} -m controller.cli controller --station {station} --backend {backend} "
                + " ".join(extra),
            ]
        self._log = open(self.work / "server.log", "ab")  # noqa: SIM115 - closed in stop/kill
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=self.env, stdout=self._log,
                                     stderr=self._log)  # fmt: skip
        wait_for(self._healthy, timeout_s, "the server")
        self.served = True
        token = httpx.post(  # the password hash takes seconds when ten servers start at once
            f"{self.base}/auth/token",
            data={"username": self.username, "password": self.password},
            timeout=60.0,
        ).json()["access_token"]
        self.client = httpx.Client(
            base_url=self.base, headers={"Authorization": f"Bearer {token}"}, timeout=30.0
        )
        if self.controller:
            wait_for(lambda: self.status()["alive"], timeout_s, "the controller")
        self.settle()
        return self

    def _healthy(self) -> bool:
        assert self.proc is not None
        code = self.proc.poll()
        if code is not None:
            self._close()
            log = (self.work / "server.log").read_text(errors="replace")
            raise ServerExitedError(code, log)
        return httpx.get(f"{self.base}/health", timeout=1.0).status_code == 200

    def settle(self, timeout_s: float = 15.0) -> None:
        """Wait until the server's start-up work (its dry-run worker's imports) is done: its
        CPU use over 0.5 s below 20 % of a core. An operator checks the patient before the
        first trial anyway; on a VM a saturated core also makes the hypervisor take time from
        the controller's core."""
        assert self.proc is not None
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            c0 = _cpu_s(self.proc.pid)
            time.sleep(0.5)
            if _cpu_s(self.proc.pid) - c0 < 0.1:
                return

    def status(self) -> dict[str, Any]:
        assert self.client is not None
        return dict(self.client.get("/status").json()["controller"])

    def kill(self) -> None:
        """SIGKILL the server (its controller, in a session of its own, lives on)."""
        assert self.proc is not None
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=10)
        self._close()

    def stop(self) -> None:
        """SIGTERM the server (it stops its controller) and wait."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self._close()
        pid = _holder(self.station) if self.served else None
        if pid is not None:  # a controller nobody stopped (a server killed last): stop it
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGTERM)

    def _close(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None
        if self._log is not None:
            self._log.close()
            self._log = None

    # ---- helpers -------------------------------------------------------------------------
    def api(self) -> httpx.Client:
        assert self.client is not None
        return self.client

    def post(self, path: str, **kw: Any) -> Any:
        r = self.api().post(path, **kw)
        if r.status_code >= 400:
            raise AssertionError(f"POST {path}: {r.status_code} {r.text[:400]}")
        return r.json()

    def reset_fault_if_latched(self) -> None:
        """After a kill the adopted controller has HEARTBEAT_LOST latched (after an e-stop,
        ESTOP): reset it. Where the unpowered shoulder crept past its limit meanwhile, the
        reset is refused for the range, and the return into range (which clears the latch as
        a reset does) is what brings it back."""
        st = self.status()
        if not (st["safety_state"] in ("FAULT", "ESTOP") or st["faults"]):
            return
        r = self.api().post("/status/reset-fault", json={"reason": "reset after a test's trip"})
        if r.status_code == 409 and "return_to_range" in r.text:
            self.return_to_range()
        elif r.status_code >= 400:
            raise AssertionError(f"POST /status/reset-fault: {r.status_code} {r.text[:400]}")
        wait_for(lambda: self.status()["safety_state"] in ("OFF", "IDLE"), 10.0, "reset")

    def return_to_range(self) -> str:
        """Bring the arm back inside the patient's range; wait until it holds there."""
        reason = self.post(
            "/status/return-to-range", json={"reason": "the shoulder sank while unpowered"}
        )["reason"]
        wait_for(
            lambda: (s := self.status())["safety_state"] == "IDLE" and s["mode"] == "hold",
            10.0,
            "the return into range",
        )
        return str(reason)

    def into_range(self) -> None:
        """Return the arm into the patient's range, best effort (a latched fault is reset
        first; a return that is refused, or that trips on the way, is left to the caller's
        next try)."""
        self.reset_fault_if_latched()
        r = self.api().post("/status/return-to-range", json={"reason": "the arm sank, unpowered"})
        if r.status_code >= 400:
            return
        with contextlib.suppress(TimeoutError):
            wait_for(
                lambda: (
                    (s := self.status())["safety_state"] in ("FAULT", "ESTOP")
                    or (s["safety_state"] == "IDLE" and s["mode"] == "hold")
                ),
                30.0,
                "the return into range",
            )

    def start_trial(self, sid: str, protocol_id: str) -> dict[str, Any]:
        """Start a trial; the unpowered arm sinks slowly out of the patient's range (just
        inside it, a return is refused, and by the power-on it may be out): return it and try
        again, up to five times."""
        for _ in range(5):
            self.into_range()
            r = self.api().post(f"/sessions/{sid}/trials", json={"protocol_id": protocol_id})
            if r.status_code < 400:
                return dict(r.json())
            assert r.status_code == 409, r.text
        raise AssertionError(f"the trial could not start: {r.text}")

    def ready_session(self, code: str) -> str:
        """A session with a fit and a complete don checklist; returns its id."""
        p = self.post("/patients", json={**PATIENT, "code": code})
        sid = str(self.post("/sessions", json={"patient_id": p["id"]})["id"])
        self.post(f"/sessions/{sid}/fit", json=FIT)
        cl = self.post(f"/sessions/{sid}/checklists", json={"kind": "don"})
        for step in cl["steps"]:
            self.post(f"/sessions/{sid}/checklists/{cl['id']}/steps/{step['key']}/confirm",
                      json={})  # fmt: skip
        return sid


def _children(pid: int) -> list[int]:
    """Processes whose parent is ``pid`` (Linux /proc)."""
    kids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            with contextlib.suppress(OSError, IndexError, ValueError):
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    kids.append(int(d.name))
    return kids


def _cpu_s(pid: int) -> float:
    """CPU time (user + system) of ``pid`` and its children, s."""
    tck = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for p in [pid, *_children(pid)]:
        with contextlib.suppress(OSError, IndexError, ValueError):
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / tck
    return total


def _holder(station: str) -> int | None:
    from controller.rt.link import station_holder_pid

    return station_holder_pid(station)
