"""The live plots in a real browser: traces drawn from the stream, limit lines, and only the
charts on screen redrawn (a chart scrolled out of view costs nothing and catches up on return).
"""

from __future__ import annotations

import time

from playwright.sync_api import Page, expect

from tests.web.conftest import Console
from tests.web.test_smoke_browser import login

DRAWS = "() => window.__limpactTelemetry.latencies().length"

# pixels of a chart's trace layer that are not transparent, and of which colour family
TRACE_PIXELS = """(label) => {
  const fig = [...document.querySelectorAll('[role=img]')].find(
    (e) => e.getAttribute('aria-label') === label);
  const c = fig.querySelectorAll('canvas')[1];
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  let inked = 0, blue = 0;
  for (let i = 0; i < d.length; i += 4) {
    if (d[i + 3] > 0) inked++;
    if (d[i + 3] > 128 && d[i + 2] > 120 && d[i] < 80) blue++;
  }
  return { inked, blue };
}"""


def _draws_over(page: Page, seconds: float) -> int:
    n0 = int(page.evaluate(DRAWS))
    time.sleep(seconds)
    return int(page.evaluate(DRAWS)) - n0


def test_live_plots_draw_the_stream_and_skip_charts_out_of_view(
    page: Page, console: Console
) -> None:
    login(page, console, "operator")
    page.goto(console.url + "/#/station")
    plots = page.get_by_role("region", name="Live plots")
    plots.scroll_into_view_if_needed()
    chart = page.get_by_role("img", name="q1 shoulder abduction: angle")
    expect(chart).to_be_visible()
    page.wait_for_function(f"() => ({DRAWS})() > 5", timeout=30_000)
    # the measured angle is drawn (blue) on the trace layer, and the legend says what is what;
    # the trace grows from the right as the 10 s window fills, so give it a second or two on a
    # loaded machine (each second of samples is about a tenth of the chart's width)
    label = "q1 shoulder abduction: angle"
    deadline = time.monotonic() + 10.0
    ink = page.evaluate(TRACE_PIXELS, label)
    while ink["blue"] <= 50 and time.monotonic() < deadline:
        time.sleep(0.2)
        ink = page.evaluate(TRACE_PIXELS, label)
    assert ink["blue"] > 50, ink
    expect(plots.get_by_text("measured (deg)").first).to_be_visible()
    expect(plots.get_by_text("reference (N m)").first).to_be_visible()
    # the traces move: redraws keep coming while a chart is on screen
    assert _draws_over(page, 2.0) >= 2

    # scrolled to the top of the page no chart is on screen: no redraw at all
    page.evaluate("() => window.scrollTo(0, 0)")
    expect(page.get_by_role("heading", name="Station", exact=True)).to_be_in_viewport()
    time.sleep(0.5)
    assert _draws_over(page, 1.5) == 0
    # back on screen, they draw again
    plots.scroll_into_view_if_needed()
    page.wait_for_function(f"(n) => ({DRAWS})() > n", arg=int(page.evaluate(DRAWS)))
    assert _draws_over(page, 2.0) >= 2
