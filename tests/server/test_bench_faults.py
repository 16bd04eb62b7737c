"""benchmarks/bench_faults.py without a server: a case is one registered function, and the
verdict needs every trial stopped within 100 ms (or, for a case that must not stop the program,
every trial completed untripped and no stop), its outcome recorded, what was stored intact,
the next request answered, the case's own checks held and the audit chain whole."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))

from bench_faults import CASES, Bench, CaseReport, Fault, TrialFigures, case


def _good(stop_s: float) -> TrialFigures:
    return TrialFigures(stop_s=stop_s, outcome="failed", intact=True, answered=True)


def test_the_cases_are_registered_and_a_case_is_one_function() -> None:
    assert {"recording-disk-full", "data-disk-full", "estop-during-stall", "hostile-body"} <= set(
        CASES
    )
    assert not CASES["hostile-body"].expects_stop  # its target: the program unaffected
    assert all(CASES[n].expects_stop for n in ("recording-disk-full", "estop-during-stall"))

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


def _unaffected(**kw: object) -> TrialFigures:
    fig = TrialFigures(outcome="completed", intact=True, answered=True, untripped=True)
    fig.checks = {"413 anonymous, unread": True, "heartbeat age < 50 ms": True}
    fig.figures = {"heartbeat_age_max_ms": 21.0}
    for k, v in kw.items():
        setattr(fig, k, v)
    return fig


def test_a_case_that_must_not_stop_the_program_needs_every_trial_unaffected() -> None:
    def report(*trials: TrialFigures, audit_ok: bool = True) -> CaseReport:
        return CaseReport("h", list(trials), audit_ok=audit_ok, expects_stop=False)

    ok = report(_unaffected(), _unaffected(figures={"heartbeat_age_max_ms": 33.0}))
    s = ok.summary()
    assert ok.met and (s["stopped"], s["stop_max_ms"], s["completed_untripped"]) == (0, None, 2)
    assert s["target"].startswith("unaffected")
    assert s["figures"] == {"heartbeat_age_max_ms": {"median": 27.0, "max": 33.0}}
    assert not report(_unaffected(), _unaffected(untripped=False, outcome="tripped")).met
    assert not report(_unaffected(stop_s=0.02)).met  # a stop is a failure here, however soon
    assert not report(_unaffected(checks={"heartbeat age < 50 ms": False})).met
    assert not report(_unaffected(answered=False)).met
    assert not report(_unaffected(intact=False)).met
    assert not report(_unaffected(), audit_ok=False).met
    assert not report().met
    # the same trials under a stop target: no stop, not met
    assert not CaseReport("h", [_unaffected()], audit_ok=True).met
