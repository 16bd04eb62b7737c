"""The console under its users: 10 dashboards and the 3D view open in headless chromium.

Starts a real ``limpact serve`` (simulated controller, real-time as in production unless
``--no-realtime``) with an operator account, opens ``--dashboards`` pages (default 10) of the
live plots and one of the 3D view in Debian's chromium, and measures, in one run:

- **telemetry end to end**: for every frame a page draws, the time from the newest sample's
  tick (the controller's clock, ``epoch_unix_s + t_s``) to the draw, measured in the page
  (``window.__limpactTelemetry``); p50 and p99 over all dashboards; target p99 <= 50 ms;
- **the controller's missed deadlines** with the pages open against without (the pages on
  ``about:blank``), in interleaved blocks ordered ABBA as ``bench_api.py`` does, every sample
  of the ring read through ``LinkClient`` and judged by the server's own rule; the ratio and
  its bootstrap 95 % interval; target: no worse beyond the noise;
- **the server's heartbeat age** as the controller sees it, sampled every 5 ms throughout;
  target: under 50 ms at all times;
- **first page load** (navigation start to the login form shown, and to the logged-in shell),
  target <= 1 s on localhost, and **the built JavaScript** gzipped, target <= 300 kB.

    .venv/bin/python benchmarks/bench_console.py [--dashboards 10] [--pairs 6] [--block-s 10]
        [--no-realtime] [--no-viewer]

Exit code 1 when a target is missed.
"""

from __future__ import annotations

import argparse
import gzip
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from playwright.sync_api import ViewportSize

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_api import RingReader, block_schedule, ratio_interval  # noqa: E402

from tests.server.live import LiveServer  # noqa: E402
from tests.web.conftest import CHROMIUM, CHROMIUM_ARGS, WEB_DIST  # noqa: E402

DASHBOARD = "#/station"  # the live plots
VIEWER = "#/viewer"
#: A station PC's screen: the dashboards are scrolled to their live plots, which then fill it
#: (only charts on screen are redrawn, so a smaller window would flatter the figures).
VIEWPORT: ViewportSize = {"width": 1920, "height": 1080}


def open_page(page: Any, url: str, target: str) -> None:
    """Open ``target``; a dashboard is scrolled to its live plots, as an operator watches it."""
    page.goto(url + "/" + target)
    if target == DASHBOARD:
        page.get_by_role("region", name="Live plots").scroll_into_view_if_needed()


def bundle_gzip_kb() -> float:
    """The built JavaScript, gzipped (level 9, as a server would), kB."""
    total = 0
    for js in (WEB_DIST / "assets").glob("*.js"):
        total += len(gzip.compress(js.read_bytes(), compresslevel=9))
    return total / 1000.0


class HeartbeatWatch(threading.Thread):
    """Samples the server heartbeat's age, as the controller reads it, every 5 ms."""

    def __init__(self, reader: RingReader) -> None:
        super().__init__(daemon=True)
        self.client = reader.client
        self.ages: list[float] = []
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.wait(0.005):
            self.ages.append(self.client.server_heartbeat_age_s())

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=2.0)


def _login(context: Any, url: str, user: str, password: str) -> None:
    """A cookie login for the whole context (the same request the login page makes)."""
    r = context.request.post(
        f"{url}/api/v1/auth/login",
        data={"username": user, "password": password},
        headers={"Origin": url},
    )
    if r.status != 200:
        raise RuntimeError(f"login failed: {r.status} {r.text()}")
    token = r.json()["csrf_token"]
    context.add_init_script(f"sessionStorage.setItem('limpact.csrf', {token!r});")


def _page_latency(page: Any) -> list[float]:
    got = page.evaluate(
        "() => (window.__limpactTelemetry ? window.__limpactTelemetry.latencies() : [])"
    )
    return [float(x) for x in got]


def first_load(browser: Any, url: str, user: str, password: str) -> tuple[float, float]:
    """Seconds from navigation start to the login form, and to the logged-in shell."""
    ctx = browser.new_context()
    page = ctx.new_page()
    t0 = time.perf_counter()
    page.goto(url + "/")
    page.get_by_label("User name").wait_for()
    login_s = time.perf_counter() - t0
    _login(ctx, url, user, password)
    page = ctx.new_page()  # a fresh load with the login's cookie
    t0 = time.perf_counter()
    page.goto(url + "/" + DASHBOARD)
    page.get_by_role("navigation", name="Main").wait_for()
    shell_s = time.perf_counter() - t0
    ctx.close()
    return login_s, shell_s


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its figures; exit 1 when a target is missed."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dashboards", type=int, default=10, help="live-plot pages (default 10)")
    p.add_argument("--pairs", type=int, default=6, help="idle/open block pairs (default 6)")
    p.add_argument("--block-s", type=float, default=10.0, help="seconds per block (default 10)")
    p.add_argument("--no-realtime", action="store_true", help="controller without SCHED_FIFO")
    p.add_argument("--no-viewer", action="store_true", help="leave the 3D view out")
    args = p.parse_args(argv)
    if not 1 <= args.dashboards <= 30:
        p.error(f"--dashboards {args.dashboards} is out of range; allowed 1-30")
    if not 1 <= args.pairs <= 50 or not 2.0 <= args.block_s <= 300.0:
        p.error("--pairs must be in 1..50 and --block-s in [2, 300]")
    if not (WEB_DIST / "index.html").is_file():
        p.error(f"no console build in {WEB_DIST}: run `npm ci && npm run build` in web/")

    from playwright.sync_api import sync_playwright

    ok = True
    kb = bundle_gzip_kb()
    print(f"built JavaScript, gzipped: {kb:.1f} kB (target <= 300 kB)")
    ok &= kb <= 300.0

    with tempfile.TemporaryDirectory(prefix="limpact-bench-console-") as work:
        server = LiveServer(Path(work), realtime=not args.no_realtime)
        password = server.add_user("operator", "operator")
        server.start()
        url = f"http://127.0.0.1:{server.port}"
        reader = RingReader(server.station)
        reader.start()
        beat = HeartbeatWatch(reader)
        beat.start()
        try:
            with sync_playwright() as pw:
                browser = pw.chromium.launch(
                    executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS
                )
                loads = [first_load(browser, url, "operator", password) for _ in range(5)]
                login_s = statistics.median(x[0] for x in loads)
                shell_s = statistics.median(x[1] for x in loads)
                print(
                    f"first page load (median of 5): login form {1000 * login_s:.0f} ms, "
                    f"logged-in shell {1000 * shell_s:.0f} ms (target <= 1000 ms)"
                )
                ok &= max(login_s, shell_s) <= 1.0

                ctx = browser.new_context(viewport=VIEWPORT)
                _login(ctx, url, "operator", password)
                targets = [DASHBOARD] * args.dashboards + ([] if args.no_viewer else [VIEWER])
                pages = [ctx.new_page() for _ in targets]
                latencies: list[float] = []
                counts: dict[str, np.ndarray] = {}
                per_block: dict[str, list[tuple[int, int]]] = {"idle": [], "open": []}
                for kind, k in block_schedule(args.pairs):
                    name = "open" if kind == "load" else "idle"
                    for page, target in zip(pages, targets, strict=True):
                        if name == "open":
                            open_page(page, url, target)
                        else:
                            page.goto("about:blank")
                    time.sleep(2.0)  # the pages' start is not counted
                    reader.phase = f"{name}-{k}"
                    time.sleep(args.block_s)
                    reader.phase = f"gap-{name}-{k}"
                    if name == "open":
                        for page in pages[: args.dashboards]:
                            latencies += _page_latency(page)
                    t = reader.timing(f"{name}-{k}")
                    per_block[name].append((int(t.missed), int(t.samples)))
                browser.close()
        finally:
            beat.stop()
            reader.stop()
            server.stop()

    for name, blocks in per_block.items():
        counts[name] = np.array(blocks, dtype=float)
    lat_ms = np.array(latencies) * 1000.0
    if lat_ms.size:
        p50, p99 = np.percentile(lat_ms, [50, 99])
        print(
            f"telemetry tick -> drawn: {lat_ms.size} frames over {args.dashboards} dashboards, "
            f"p50 {p50:.1f} ms, p99 {p99:.1f} ms (target p99 <= 50 ms)"
        )
        ok &= p99 <= 50.0
    else:
        print("telemetry tick -> drawn: no frames drawn (target missed)")
        ok = False
    idle, opened = counts["idle"], counts["open"]
    idle_rate = idle[:, 0].sum() / max(1.0, idle[:, 1].sum())
    open_rate = opened[:, 0].sum() / max(1.0, opened[:, 1].sum())
    lo, hi = ratio_interval(idle, opened)
    ratio = open_rate / idle_rate if idle_rate else (float("inf") if open_rate else 1.0)
    print(
        f"missed deadlines: pages open {int(opened[:, 0].sum())} of {int(opened[:, 1].sum())}, "
        f"none {int(idle[:, 0].sum())} of {int(idle[:, 1].sum())}; ratio {ratio:.2f} "
        f"(95 % interval {lo:.2f}-{hi:.2f}; target: no worse beyond the noise, lower bound <= 1)"
    )
    ok &= lo <= 1.0
    ages_ms = np.array(beat.ages) * 1000.0
    print(
        f"server heartbeat age as the controller sees it: {ages_ms.size} samples, "
        f"median {np.median(ages_ms):.1f} ms, max {ages_ms.max():.1f} ms (target < 50 ms)"
    )
    ok &= float(ages_ms.max()) < 50.0
    print("all targets met" if ok else "TARGET MISSED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
