"""benchmarks/bench_faults.py without a server: a case is one registered function, and the
verdict needs every trial stopped within 100 ms, its outcome recorded, what was stored intact,
the next request answered and the audit chain whole."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))

from bench_faults import CASES, Bench, CaseReport, Fault, TrialFigures, case


def _good(stop_s: float) -> TrialFigures:
    return TrialFigures(stop_s=stop_s, outcome="failed", intact=True, answered=True)


def test_the_disk_cases_are_registered_and_a_case_is_one_function() -> None:
    assert {"recording-disk-full", "data-disk-full"} <= set(CASES)

    @case("example-fault", trial_seconds=2.0)
    def example(bench: Bench) -> Fault:
        return Fault(at=0.0)

    try:
        assert CASES["example-fault"].inject is example
        assert (
            CASES["example-fault"].trial_seconds == 2.0 and CASES["example-fault"].prepare is None
        )
    finally:
        del CASES["example-fault"]


def test_the_verdict_needs_every_trial_within_the_target() -> None:
    report = CaseReport("x", [_good(0.012), _good(0.030), _good(-0.004)], audit_ok=True)
    s = report.summary()
    assert (s["stopped"], s["stop_median_ms"], s["stop_max_ms"]) == (3, 12.0, 30.0)
    assert report.met
    assert not CaseReport("x", [_good(0.012), _good(0.101)], audit_ok=True).met
    assert not CaseReport("x", [_good(0.012), TrialFigures()], audit_ok=True).met  # played on
    lost = TrialFigures(stop_s=0.01, outcome=None, intact=True, answered=True)
    assert not CaseReport("x", [lost], audit_ok=True).met
    assert not CaseReport("x", [_good(0.01)], audit_ok=False).met
    assert not CaseReport("x", [], audit_ok=True).met
