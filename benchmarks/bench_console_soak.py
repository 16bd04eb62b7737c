"""A long session with the live plots open: the page's JS heap and the stream's dropped frames.

Starts a real ``limpact serve`` (simulated controller) and opens the live-plot page in headless
chromium (``--enable-precise-memory-info``) for ``--minutes`` (default 30). Every 30 s it reads
the page's used JS heap (after a garbage collection through the DevTools protocol, so that the
figure is what the page keeps, not what it has not yet freed) and the telemetry client's
counters (frames received, frames the server dropped for it, reconnects). It prints the heap's
growth from the first minute to the end and the frames dropped.

Targets: heap growth <= 20 MB; 0 frames dropped while the browser keeps up.

    .venv/bin/python benchmarks/bench_console_soak.py [--minutes 30] [--no-realtime]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_console import DASHBOARD, VIEWPORT, _login, open_page  # noqa: E402

from tests.server.live import LiveServer  # noqa: E402
from tests.web.conftest import CHROMIUM, CHROMIUM_ARGS, WEB_DIST  # noqa: E402


def _heap_mb(page: Any, cdp: Any) -> float:
    cdp.send("HeapProfiler.collectGarbage")
    return float(page.evaluate("() => performance.memory.usedJSHeapSize")) / 1e6


def _counters(page: Any) -> dict[str, float]:
    got = page.evaluate(
        "() => (window.__limpactTelemetry ? window.__limpactTelemetry.counters() : {})"
    )
    return {str(k): float(v) for k, v in dict(got).items()}


def main(argv: list[str] | None = None) -> int:
    """Run the soak and print its figures; exit 1 when a target is missed."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=30.0, help="length of the run (default 30)")
    p.add_argument("--no-realtime", action="store_true", help="controller without SCHED_FIFO")
    args = p.parse_args(argv)
    if not 1.0 <= args.minutes <= 24 * 60:
        p.error(f"--minutes {args.minutes:g} is out of range; allowed 1-1440")
    if not (WEB_DIST / "index.html").is_file():
        p.error(f"no console build in {WEB_DIST}: run `npm ci && npm run build` in web/")

    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory(prefix="limpact-soak-") as work:
        server = LiveServer(Path(work), realtime=not args.no_realtime)
        password = server.add_user("operator", "operator")
        server.start()
        url = f"http://127.0.0.1:{server.port}"
        samples: list[tuple[float, float, dict[str, float]]] = []
        try:
            with sync_playwright() as pw:
                browser = pw.chromium.launch(
                    executable_path=str(CHROMIUM),
                    headless=True,
                    args=[*CHROMIUM_ARGS, "--enable-precise-memory-info"],
                )
                ctx = browser.new_context(viewport=VIEWPORT)
                _login(ctx, url, "operator", password)
                page = ctx.new_page()
                cdp = ctx.new_cdp_session(page)
                open_page(page, url, DASHBOARD)
                page.get_by_role("navigation", name="Main").wait_for()
                t0 = time.monotonic()
                end = t0 + 60.0 * args.minutes
                while True:
                    now = time.monotonic()
                    samples.append((now - t0, _heap_mb(page, cdp), _counters(page)))
                    el, mb, c = samples[-1]
                    print(
                        f"{el / 60:5.1f} min  heap {mb:6.1f} MB  "
                        f"frames {c.get('frames', 0):.0f} dropped {c.get('dropped', 0):.0f} "
                        f"reconnects {c.get('reconnects', 0):.0f}",
                        flush=True,
                    )
                    if now >= end:
                        break
                    page.wait_for_timeout(min(30_000.0, max(1.0, (end - now) * 1000.0)))
                browser.close()
        finally:
            server.stop()

    base = next((mb for el, mb, _ in samples if el >= 60.0), samples[0][1])
    growth = samples[-1][1] - base
    last = samples[-1][2]
    dropped = last.get("dropped", 0.0)
    print(
        f"JS heap: {base:.1f} MB after the first minute, {samples[-1][1]:.1f} MB at "
        f"{samples[-1][0] / 60:.1f} min: growth {growth:+.1f} MB (target <= 20 MB)"
    )
    print(
        f"stream: {last.get('frames', 0):.0f} frames, {dropped:.0f} dropped by the server, "
        f"{last.get('reconnects', 0):.0f} reconnects (target: 0 dropped)"
    )
    ok = growth <= 20.0 and dropped == 0
    print("all targets met" if ok else "TARGET MISSED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
