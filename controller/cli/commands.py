"""The controller's commands of the ``limpact`` command line: ``sim``, ``controller``, ``doctor``.

They register themselves through the entry points ``limpact.commands`` (``pyproject.toml``);
the dispatcher, :mod:`controller.cli`, imports this module to run or list one of them, so at
import time it loads the standard library only (the control stack when a command runs).

    limpact sim tracking --profile slow|fast --load none|dummy [--model-error-seeds N]
        [--plot FILE.png] [--json]
    limpact sim torque-bandwidth --amplitude 1 --amplitude 5 ... [--bits 14] [--plot FILE.png]
    limpact sim gravity [--model-error-seeds N] [--plot FILE.png] [--json]
    limpact sim cycloid --joint N --amplitude 1.3 --max-velocity 6.5 [--plot FILE.png] [--json]
    limpact sim endpoint [--lines 28] [--seed N] [--plot FILE.png] [--json]
    limpact sim sensitivity [--param NAME ...] [--metric NAME ...] [--delta 0.2] [--plot FILE.png]
                            [--json]
    limpact controller [--backend sim|daq] [--station NAME] [--config FILE] [--seconds S]
                       [--pacing METHOD] [--spin-us US] [--cpu N] [--no-realtime] [--json]
    limpact doctor [--seconds N] [--json] [--pacing METHOD] [--spin-us US] [--cpu N]
                   [--no-realtime]

Bad arguments give one line that names the value and the allowed range, and exit code 2; no
traceback reaches the user.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import warnings
from typing import Any

from controller.cli import Command, Parser
from controller.rt.pacing import PACING_METHODS  # standard library only: cheap at start-up

__all__ = ["CONTROLLER", "DOCTOR", "SIM", "VIEW"]


def _num(v: Any, nd: int = 1) -> str:
    if v is None:
        return "N.A."
    if isinstance(v, float):
        if math.isinf(v):
            return "inf"
        return f"{v:.{nd}f}"
    return str(v)


def _table(headers: list[str], rows: list[list[Any]]) -> str:
    cells = [headers] + [[_num(c) for c in r] for r in rows]
    widths = [max(len(str(r[i])) for r in cells) for i in range(len(headers))]
    lines = ["  ".join(str(c).rjust(w) for c, w in zip(r, widths, strict=True)) for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _print_tracking(r: dict[str, Any]) -> None:
    print(
        f"Tracking, {r['profile']} cycloids, load {r['load']} (Table V; paper Sim and "
        f"{'Exp. D.' if r['load'] == 'dummy' else 'Exp.'} beside ours)"
    )
    print(
        f"start {r['start_deg']} deg, amplitudes {r['amplitudes_deg']} deg, "
        f"ramp periods {r['periods_s']} s"
    )
    rows = [
        [
            j["joint"],
            j["tracking_error_mrad"],
            j["paper_tracking_error_mrad_sim"],
            j["paper_tracking_error_mrad_exp"],
            j["overshoot_pct"],
            j["static_error_mrad"],
            j["settling_time_ms"],
            j["coupling_error_mrad"],
            j["coupling_from_joint"],
        ]
        for j in r["joints"]
    ]
    print(
        _table(
            [
                "joint",
                "track mrad",
                "paper sim",
                "paper exp",
                "overshoot %",
                "static mrad",
                "settle ms",
                "coupling mrad",
                "from",
            ],
            rows,
        )
    )
    print(f"stable: {r['stable']}   real-time factor: {r['realtime_factor']:.1f}x")
    me = r.get("with_model_error")
    if me:
        print(
            f"with the seeded model error ({me['seeds']} seeds: masses sd "
            f"{100 * me['mass_sd']:g} %, spring stiffness sd {100 * me['stiffness_sd']:g} %; a "
            "prediction: nothing was chosen on it), median [min - max] over the seeds:"
        )

        def cell(m: dict[str, float]) -> str:
            return f"{m['median']:.1f} [{m['min']:.1f} - {m['max']:.1f}]"

        rows = [
            [
                j["joint"],
                cell(j["tracking_error_mrad"]),
                j["paper_tracking_error_mrad_exp"],
                cell(j["overshoot_pct"]),
                cell(j["static_error_mrad"]),
                cell(j["coupling_error_mrad"]),
            ]
            for j in me["joints"]
        ]
        heads = ["joint", "track mrad", "paper exp", "overshoot %", "static mrad", "coupling mrad"]
        print(_table(heads, rows))
        print(f"stable with every seed: {all(me['stable'])}")


def _print_bandwidth(r: dict[str, Any]) -> None:
    print("Torque bandwidth of the controlled motor, output locked (Table III)")
    rows = [
        [
            a["amplitude_nm"],
            a["bandwidth_3db_hz"],
            a["paper_bandwidth_3db_hz"],
            a["bandwidth_90deg_hz"],
            a["paper_bandwidth_90deg_hz"],
            a["mean_coherence_2_100hz"],
        ]
        for a in r["amplitudes"]
    ]
    print(
        _table(
            ["amplitude Nm", "-3 dB Hz", "paper", "-90 deg Hz", "paper", "coherence 2-100 Hz"], rows
        )
    )
    d = r["design"]
    gm = "inf" if d["gain_margin_db"] is None else f"{d['gain_margin_db']:.1f} dB"
    print(
        f"designed loop C*P_hat: phase margin {d['phase_margin_deg']:.1f} deg (paper 114), "
        f"gain margin {gm} (paper inf), closed-loop bandwidth {_num(d['bandwidth_hz'])} Hz "
        f"(paper 56)"
    )


def _print_gravity(r: dict[str, Any]) -> None:
    print("Wrist force over the test poses (Section V-D)")
    rows = [
        [k, r[k]["mean_n"], r[k]["std_n"], r["paper"][k]["mean_n"], r["paper"][k]["std_n"]]
        for k in ("without", "with")
    ]
    me = r.get("with_model_error")
    if me:
        rows.append(
            [f"with, seeded model error ({me['seeds']} seeds)", me["mean_n"], me["std_n"],
             r["paper"]["with"]["mean_n"], r["paper"]["with"]["std_n"]]
        )  # fmt: skip
    print(_table(["gravity compensation", "mean N", "std N", "paper mean", "paper std"], rows))
    print(f"controller model mass error: {r['controller_mass_error']}")
    if me:
        print(
            f"seeded model error: masses sd {100 * me['mass_sd']:g} %, spring stiffness sd "
            f"{100 * me['stiffness_sd']:g} % (a prediction: nothing was chosen on it); "
            f"mean per seed {', '.join(f'{v:.2f}' for v in me['per_seed_mean_n'])} N"
        )


def _print_cycloid(r: dict[str, Any]) -> None:
    print(
        f"Cycloid on joint {r['joint']}: {r['amplitude_rad']} rad at "
        f"{r['max_velocity_rad_s']} rad/s (period {r['period_s']:.3f} s)"
    )
    print(
        f"max tracking error {r['max_tracking_error_mrad']:.1f} mrad = "
        f"{r['max_tracking_error_pct']:.2f} % of the amplitude (paper: 7 %)"
    )


def _print_endpoint(r: dict[str, Any]) -> None:
    p = r["paper"]
    print(
        f"Endpoint accuracy along {len(r['lines'])} rails (Section V-E), closed loop in zero "
        f"impedance, seed {r['seed']}; predicted, nothing calibrated on it"
    )
    rows = [
        [
            ln["line"],
            ln["stroke_mm"],
            ln["travel_mm"],
            f"{ln['deviation_mm']:.3f}",
            f"{ln['max_distance_mm']:.3f}",
            f"{ln['max_estimate_error_mm']:.2f}",
            ln["max_rail_force_n"],
        ]
        for ln in r["lines"]
    ]
    headers = ["line", "stroke mm", "travel mm", "deviation mm", "max dist mm", "max err mm"]
    print(_table([*headers, "max force N"], rows))
    print(
        "deviation: std of the distance to the SVD line; max err: estimated vs true endpoint; "
        "force: rail on the endpoint"
    )
    d = r["deviation_mm"]
    print(
        f"deviation: mean {d['mean']:.3f} mm, min {d['min']:.3f}, max {d['max']:.3f} "
        f"(paper {p['deviation_mm_min']}-{p['deviation_mm_max']} mm, mean "
        f"{p['deviation_mm_mean']}, {p['lines']} lines); "
        f"inside the paper's band: {'yes' if r['in_paper_band'] else 'no'}"
    )
    print(f"runtime {r['runtime_s']:.1f} s, closed loop at {r['realtime_factor']:.1f}x real time")


def _add_sim_arguments(sim: argparse.ArgumentParser) -> None:
    simsub = sim.add_subparsers(dest="experiment", required=True, parser_class=Parser)

    p = simsub.add_parser("tracking", help="four-cycloid tracking test (Fig. 13, Table V)")
    p.add_argument("--profile", choices=["slow", "fast"], default="slow")
    p.add_argument("--load", choices=["none", "dummy"], default="none")
    p.add_argument(
        "--model-error-seeds",
        type=int,
        default=4,  # experiments.TRACKING_MODEL_ERROR_SEEDS (not imported at parse time)
        metavar="N",
        help="also run with the seeded model error of seeds 0..N-1 (0-64, default 4; 0: none; "
        "each seed is one more run)",
    )
    p.add_argument("--plot", metavar="FILE.png", help="reference, measured and error per joint")
    p.add_argument("--json", action="store_true")

    p = simsub.add_parser("torque-bandwidth", help="PRBS torque bandwidth (Table III, Fig. 12)")
    p.add_argument(
        "--amplitude",
        type=float,
        action="append",
        metavar="NM",
        help="PRBS amplitude in N m (repeatable; default 1 5 10 15 20)",
    )
    p.add_argument("--bits", type=int, default=14, help="PRBS register length (default 14)")
    p.add_argument("--repetitions", type=int, default=5)
    p.add_argument("--plot", metavar="FILE.png")
    p.add_argument("--json", action="store_true")

    p = simsub.add_parser("gravity", help="wrist-force test with and without compensation")
    p.add_argument(
        "--model-error-seeds",
        type=int,
        default=8,
        metavar="N",
        help="also run with the seeded model error of seeds 0..N-1 (0-64, default 8; 0: none)",
    )
    p.add_argument("--plot", metavar="FILE.png", help="the wrist force per pose, with the paper's")
    p.add_argument("--json", action="store_true")

    p = simsub.add_parser("cycloid", help="one joint through a fast cycloid (the abstract)")
    p.add_argument("--joint", default="4", help="joint 1-4 or q1-q4 (default 4, the elbow)")
    p.add_argument("--amplitude", type=float, default=1.3, help="rad")
    p.add_argument("--max-velocity", type=float, default=6.5, help="rad/s")
    p.add_argument("--load", choices=["none", "dummy"], default="none")
    p.add_argument("--plot", metavar="FILE.png", help="reference, measured and error")
    p.add_argument("--json", action="store_true")

    p = simsub.add_parser("endpoint", help="endpoint accuracy along linear rails (Section V-E)")
    p.add_argument("--lines", type=int, default=28, help="rail placements, 2-100 (default 28)")
    p.add_argument("--seed", type=int, default=0, help="model-error and placement seed (>= 0)")
    p.add_argument("--plot", metavar="FILE.png", help="draw the paths and their fitted lines")
    p.add_argument("--json", action="store_true")

    p = simsub.add_parser(
        "sensitivity", help="each plant parameter -/+20 %%: the change in every metric"
    )
    p.add_argument(
        "--param",
        action="append",
        metavar="NAME",
        help="a plant parameter (repeatable; default all): motor_friction, link_coulomb, "
        "link_damping, valve_max_flow, valve_bandwidth, valve_rate_limit, hose_delay, "
        "hose_bandwidth, chamber_compliance, leakage, spring_stiffness, supply_pressure",
    )
    p.add_argument(
        "--metric",
        action="append",
        metavar="NAME",
        help="a metric (repeatable; default all): track_q1, track_q2, track_q3, track_q4, "
        "static_mean, bw3db_1nm, bw90_1nm, bw3db_10nm, bw90_10nm, gravity_without, cycloid_pct",
    )
    p.add_argument(
        "--delta", type=float, default=0.2, help="relative perturbation, 0 <= delta < 1 (0.2)"
    )
    p.add_argument("--plot", metavar="FILE.png", help="tornado plot per metric")
    p.add_argument("--json", action="store_true")


def _run(args: argparse.Namespace) -> int:
    if args.command == "sim":
        return _run_sim(args)
    if args.command == "controller":
        return _run_controller(args)
    if args.command == "doctor":
        return _run_doctor(args)
    return 2


def _run_sim(args: argparse.Namespace) -> int:
    # The design tools (python-control, scipy, the plant identification) are imported by the
    # experiments only: ``limpact controller`` never loads them.
    warnings.filterwarnings("ignore", module="control")
    from controller.design import experiments as ex

    try:
        return _run_experiment(args, ex)
    except ex.ExperimentTrippedError as exc:
        sys.stderr.write(f"limpact: the safety layer stopped the run: {exc}\n")
        return 1


def _run_experiment(args: argparse.Namespace, ex: Any) -> int:
    from controller.design import figures

    plot: str | None = getattr(args, "plot", None)
    if plot:
        figures.check_png_path(plot)
    if args.experiment == "tracking":
        r = ex.tracking(
            args.profile,
            args.load,
            keep_traces=bool(plot),
            model_error_seeds=args.model_error_seeds,
        )
        draw = figures.tracking_figure
        printer = _print_tracking
    elif args.experiment == "torque-bandwidth":
        amps = args.amplitude or [1.0, 5.0, 10.0, 15.0, 20.0]
        r, frfs = ex.torque_bandwidth(amps, nbits=args.bits, repetitions=args.repetitions)
        if plot:
            ex.plot_bandwidth(frfs, plot)
            r["plot"] = plot
        draw = None
        printer = _print_bandwidth
    elif args.experiment == "gravity":
        r = ex.gravity(model_error_seeds=args.model_error_seeds)
        draw = figures.gravity_figure
        printer = _print_gravity
    elif args.experiment == "endpoint":
        r = _run_endpoint(args)
        draw = None
        printer = _print_endpoint
    elif args.experiment == "sensitivity":
        from controller.design.sensitivity import sensitivity

        r = sensitivity(
            args.param,
            args.metric,
            delta=args.delta,
            progress=_sensitivity_progress,
        )
        draw = figures.sensitivity_figure
        printer = _print_sensitivity
    else:
        r = ex.cycloid(
            args.joint, args.amplitude, args.max_velocity, load=args.load, keep_traces=bool(plot)
        )
        draw = figures.cycloid_figure
        printer = _print_cycloid
    if plot and draw is not None:
        figures.save(draw(r), plot)
        r.pop("traces", None)
        r["plot"] = plot
    if args.json:
        print(json.dumps(r, indent=2))
    else:
        printer(r)
        if "predicted" in r and args.experiment != "endpoint":
            print(
                "predicted: yes, nothing was calibrated on this experiment"
                if r["predicted"]
                else f"predicted: no, calibrated on it: {r['calibrated_on']}"
            )
    return 0


def _sensitivity_progress(line: str) -> None:
    sys.stderr.write(f"limpact sim sensitivity: {line}\n")
    sys.stderr.flush()


def _print_sensitivity(r: dict[str, Any]) -> None:
    pct = round(100.0 * r["delta"])
    print(
        f"Sensitivity: each plant parameter x{1 - r['delta']:g} / x{1 + r['delta']:g}, the "
        "controller nominal; cells: change of the metric in %, "
        f"-{pct} % / +{pct} % of the parameter"
    )
    names = [m["name"] for m in r["metrics"]]

    def cell(row: dict[str, Any], name: str) -> str:
        lo, hi = row["low"]["change_pct"][name], row["high"]["change_pct"][name]
        return f"{_signed(lo)}/{_signed(hi)}"

    nominal = [
        "n/a" if m["nominal"] is None else f"{m['nominal']:.3g} {m['unit']}" for m in r["metrics"]
    ]
    rows: list[list[Any]] = [["nominal", *nominal]]
    rows += [[row["name"], *(cell(row, n) for n in names)] for row in r["parameters"]]
    print(_table(["parameter", *names], rows))
    print(f"{r['runs']} runs in {r['wall_time_s']:.0f} s (PRBS {r['prbs']['bits']} bits)")


def _signed(v: float | None) -> str:
    return "n/a" if v is None else f"{v:+.1f}"


def _run_endpoint(args: argparse.Namespace) -> dict[str, Any]:
    from controller.design import endpoint as ep

    r = ep.endpoint(lines=args.lines, seed=args.seed, keep_points=bool(args.plot))
    if args.plot:
        ep.plot_endpoint(r, args.plot)
        del r["paths"]
        r["plot"] = args.plot
    return r


# ---------------------------------------------------------------- controller and doctor
_PACINGS = PACING_METHODS
#: Targets of the 1 kHz loop (issue 3), checked by ``doctor``.
_TARGET_MISSED_FRACTION = 0.001
_TARGET_LATENESS_P99_US = 250.0
_TARGET_COMPUTE_P50_US = 150.0


def _add_pacing_arguments(p: argparse.ArgumentParser) -> None:
    """The loop's pacing and real-time options, shared by ``controller`` and ``doctor``."""
    p.add_argument("--pacing", choices=_PACINGS, default=None, help="software pacing method")
    p.add_argument("--spin-us", type=float, default=None, help="spin before each deadline, us")
    p.add_argument("--cpu", type=int, default=None, help="CPU to pin to (default: the last)")
    p.add_argument("--no-realtime", action="store_true", help="do not ask for SCHED_FIFO etc.")


def _add_controller_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", choices=["sim", "daq"], default="sim")
    p.add_argument("--station", default="default", help="station name (default: default)")
    p.add_argument("--config", metavar="FILE", help="the station's DAQ config (--backend daq)")
    _add_pacing_arguments(p)
    p.add_argument(
        "--sim-overrun-streak",
        type=int,
        default=None,
        metavar="N",
        help="late ticks in a row that trip, simulated backend only (default 20)",
    )
    p.add_argument(
        "--sim-heartbeat-timeout",
        type=float,
        default=None,
        metavar="S",
        help="server heartbeat timeout, s, simulated backend only (default 0.1; at most 1)",
    )
    p.add_argument(
        "--sim-supply",
        choices=["high", "low"],
        default=None,
        help="the simulated pump unit's setting: high 8 MPa (default) or low 3.5 MPa",
    )
    p.add_argument("--seconds", type=float, default=None, help="stop after S seconds")
    p.add_argument("--json", action="store_true", help="print the final report as JSON")


def _add_doctor_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=10.0, help="how long to run (default 10)")
    _add_pacing_arguments(p)
    p.add_argument(
        "--sim-overrun-streak",
        type=int,
        default=None,
        metavar="N",
        help="late ticks in a row that trip (default 20)",
    )
    p.add_argument("--json", action="store_true")


def _say(line: str) -> None:
    """Print and flush; a closed stdout (the reader went away) must not stop the controller."""
    try:
        print(line, flush=True)
    except BrokenPipeError:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)


def _runtime_options(args: argparse.Namespace, station: str, **extra: Any) -> Any:
    from controller.rt.runtime import RuntimeOptions

    kwargs: dict[str, Any] = {"station": station, "realtime": not args.no_realtime, **extra}
    if args.pacing is not None:
        kwargs["pacing"] = args.pacing
    if args.spin_us is not None:
        kwargs["spin_us"] = args.spin_us
    if args.cpu is not None:
        kwargs["cpu"] = args.cpu
    if getattr(args, "sim_overrun_streak", None) is not None:
        kwargs["sim_overrun_streak"] = args.sim_overrun_streak
    if getattr(args, "sim_heartbeat_timeout", None) is not None:
        kwargs["sim_heartbeat_timeout_s"] = args.sim_heartbeat_timeout
    if getattr(args, "sim_supply", None) is not None:
        kwargs["sim_supply"] = args.sim_supply
    return RuntimeOptions(**kwargs)


def _pacing_text(proc: Any) -> str:
    spin_ns = getattr(proc.pacer, "spin_ns", 0)
    return f"{proc.pacing} (spin {spin_ns / 1000:g} us)" if spin_ns else proc.pacing


def _timing_line(report: Any) -> str:
    t = report.timing
    lat, comp = t.lateness_us, t.compute_us
    return (
        f"{t.ticks} ticks, missed {t.missed} ({100.0 * t.missed_fraction:.3f} %); lateness "
        f"p50/p99/max {lat[0]:.1f}/{lat[1]:.1f}/{lat[2]:.1f} us; compute p50/p99/max "
        f"{comp[0]:.1f}/{comp[1]:.1f}/{comp[2]:.1f} us"
    )


def _start_controller(options: Any) -> Any:
    """ControllerProcess.create, with the refusals turned into one line and exit code 2."""
    from controller.hw.daq import DaqUnavailable
    from controller.process import create_process
    from controller.rt.link import StationBusyError

    try:
        return create_process(options)
    except (StationBusyError, DaqUnavailable) as exc:
        sys.stderr.write(f"limpact: error: {exc}\n")
        return None


def _interrupt_start_up(signum: int, _frame: Any) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)


def _run_controller(args: argparse.Namespace) -> int:
    from controller.rt.link import check_station  # light; the control stack is imported later

    if args.seconds is not None and not (math.isfinite(args.seconds) and args.seconds > 0):
        raise ValueError(f"--seconds {args.seconds:g} is out of range; allowed > 0 s")
    # Refused before the control stack is imported (seconds): RuntimeOptions checks them too.
    check_station(args.station)
    if args.backend == "daq" and args.config is None:
        raise ValueError("backend 'daq' needs the station's config file (--config FILE)")
    extra: dict[str, Any] = {"backend": args.backend}
    if args.config is not None:
        extra["daq_config"] = args.config
    # Until the loop's own handlers are in place, SIGTERM (like Ctrl-C) interrupts the start-up
    # cleanly: ControllerProcess.create closes what it made, and so does the handler below.
    signal.signal(signal.SIGTERM, _interrupt_start_up)
    proc = None
    try:
        options = _runtime_options(args, args.station, **extra)
        proc = _start_controller(options)
        if proc is None:
            return 2
        proc.install_signal_handlers()
    except KeyboardInterrupt:
        if proc is not None:
            proc.close()
        _say("stopped during start-up")
        return 0
    try:
        _say(
            f"limpact controller: station {options.station!r} ({proc.link.path}), backend "
            f"{options.backend}, 1000 Hz, pacing {_pacing_text(proc)}, pid {os.getpid()}"
        )
        for line in proc.setup_realtime().lines():
            _say(line)
        _say("running; SIGTERM or Ctrl-C stops it (safe state first)")
        report = proc.run(args.seconds)
    finally:
        proc.close()
    if args.json:
        _say(json.dumps(report.as_dict()))
    else:
        _say(f"stopped ({report.stop_reason}): {_timing_line(report)}")
        _say(f"state when stopped {report.state_description}; left in {report.shutdown_state.name}")
    if report.error:
        sys.stderr.write(f"limpact: error: the loop failed: {report.error}\n")
        return 1
    return 0


def _doctor_checks(report: Any) -> list[tuple[str, bool]]:
    t = report.timing
    missed_pct = 100 * _TARGET_MISSED_FRACTION
    return [
        (f"missed <= {missed_pct:g} % of ticks", t.missed_fraction <= _TARGET_MISSED_FRACTION),
        (
            f"lateness p99 <= {_TARGET_LATENESS_P99_US:g} us",
            t.lateness_us[1] <= _TARGET_LATENESS_P99_US,
        ),
        (
            f"compute p50 <= {_TARGET_COMPUTE_P50_US:g} us",
            t.compute_us[0] <= _TARGET_COMPUTE_P50_US,
        ),
    ]


def _run_doctor(args: argparse.Namespace) -> int:
    from controller.commands import CommandKind

    seconds = args.seconds
    if not (math.isfinite(seconds) and 0 < seconds <= 3600):
        raise ValueError(f"--seconds {seconds:g} is out of range; allowed 0 < seconds <= 3600")
    station = f"doctor-{os.getpid()}"
    options = _runtime_options(args, station, stats_window_s=max(10.0, float(seconds)))
    proc = _start_controller(options)
    if proc is None:
        return 2
    try:
        proc.install_signal_handlers()
        # Power on: the whole control stack runs (gravity compensation in IDLE).
        ok, reason = proc.station.handle(CommandKind.POWER_ON, [], proc.tick)
        if not args.json:
            _say(
                f"limpact doctor: {seconds:g} s of the real controller loop, simulated backend, "
                f"station {station!r}, pacing {_pacing_text(proc)}"
            )
            if not ok:
                _say(f"power on refused: {reason}")
        grants = proc.setup_realtime()
        if not args.json:
            for line in grants.lines():
                _say(line)
        report = proc.run(seconds)
    finally:
        proc.close()
    checks = _doctor_checks(report)
    if args.json:
        out = report.as_dict()
        out["checks"] = {name: passed for name, passed in checks}
        _say(json.dumps(out))
    else:
        t = report.timing
        rows = [
            ["lateness us", *t.lateness_us],
            ["compute us", *t.compute_us],
        ]
        _say(_table(["", "p50", "p99", "max"], rows))
        _say(f"ticks {t.ticks}, missed {t.missed} ({100.0 * t.missed_fraction:.3f} %)")
        g = report.grants.as_dict()
        _say("realtime: " + ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in g.items()))
        for name, passed in checks:
            _say(f"{'PASS' if passed else 'FAIL'}  {name}")
        _say(f"state at the end {report.state_description}")
    if report.error:
        sys.stderr.write(f"limpact: error: the loop failed: {report.error}\n")
        return 1
    return 0


def _main(args: argparse.Namespace) -> int:
    """Run a parsed controller command; its refusals are one line on stderr."""
    try:
        return _run(args)
    except ValueError as exc:
        sys.stderr.write(f"limpact: error: {exc}\n")
        return 2
    except KeyboardInterrupt:
        return 130


SIM = Command(
    "sim",
    "experiments on the simulated LIMPACT: tracking, torque-bandwidth, gravity, cycloid, "
    "endpoint, sensitivity",
    _add_sim_arguments,
    _main,
)
CONTROLLER = Command(
    "controller", "run the 1 kHz controller of one station", _add_controller_arguments, _main
)
DOCTOR = Command(
    "doctor",
    "check the real-time loop on this computer (sim backend)",
    _add_doctor_arguments,
    _main,
)


def _add_view_arguments(parser: argparse.ArgumentParser) -> None:
    from controller.view.app import add_arguments  # standard library only at import

    add_arguments(parser)


def _view(args: argparse.Namespace) -> int:
    from controller.view.app import run

    return run(args)


VIEW = Command(
    "view", "the 3D view of a station (viser, on 127.0.0.1 only)", _add_view_arguments, _view
)
