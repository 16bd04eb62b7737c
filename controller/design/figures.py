"""Figures of the simulated experiments (``limpact sim tracking|gravity|cycloid --plot``).

Each ``*_figure`` function builds a matplotlib figure from an experiment's result (for tracking
and cycloid, run with ``keep_traces=True``) with the paper's values drawn beside ours, and
``save`` writes it as a PNG. Angles are drawn in degrees and errors in mrad, the units the
paper's figures and tables use; the results stay in SI.

* :func:`tracking_figure` - like Figs. 13/14: reference and measured angle of every joint, and
  each joint's tracking error with the paper's experimental maximum (Table V) as a band;
* :func:`bandwidth_figure` - like Fig. 12: gain, phase and coherence of the locked motor's
  torque loop per PRBS amplitude, with the paper's -3 dB and -90 deg bandwidths (Table III);
* :func:`gravity_figure` - the wrist force at every test pose without and with gravity
  compensation, beside the paper's mean and standard deviation (Section V-D);
* :func:`cycloid_figure` - the abstract's fast cycloid: reference, measured, and the error
  against the paper's 7 % of the amplitude;
* :func:`sensitivity_figure` - tornado plots of ``limpact sim sensitivity``: per metric, the
  change in % when each plant parameter is scaled down and up, sorted by effect.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from controller.device import JOINT_LABELS, N_JOINTS

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from controller.design.identify import FrequencyResponse

__all__ = [
    "bandwidth_figure",
    "check_png_path",
    "cycloid_figure",
    "gravity_figure",
    "save",
    "sensitivity_figure",
    "tracking_figure",
]

_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red")


def check_png_path(path: str) -> None:
    """Refuse, before an experiment runs, a plot file name that is not a PNG or whose folder
    does not exist, naming it and what is allowed."""
    if not path.lower().endswith(".png"):
        raise ValueError(f"plot {path!r} is not a .png file name; allowed: FILE.png")
    folder = Path(path).expanduser().parent
    if not folder.is_dir():
        raise ValueError(
            f"plot {path!r}: the folder {str(folder)!r} does not exist; allowed: a PNG file "
            "name in an existing folder"
        )


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _traces(result: dict[str, Any], experiment: str) -> dict[str, np.ndarray]:
    traces = result.get("traces")
    if not traces:
        raise ValueError(f"the result has no traces; run {experiment}(keep_traces=True)")
    return dict(traces)


def tracking_figure(result: dict[str, Any]) -> Figure:
    """Top: reference (dashed) and measured angle of each joint; below, one panel per joint:
    its tracking error during its own movement and the others', with the paper's experimental
    maximum tracking error (Table V, with or without the dummy as the run) as a grey band."""
    plt = _pyplot()
    tr = _traces(result, "tracking")
    t, ref, q = tr["t_s"], np.rad2deg(tr["ref_q_rad"]), np.rad2deg(tr["q_rad"])
    err_mrad = 1000.0 * (tr["ref_q_rad"] - tr["q_rad"])
    fig: Figure = plt.figure(figsize=(9, 9))
    grid = fig.add_gridspec(1 + N_JOINTS, 1, height_ratios=[2.2] + [1] * N_JOINTS)
    ax = fig.add_subplot(grid[0])
    for j in range(N_JOINTS):
        ax.plot(t, ref[:, j], "--", color=_COLOURS[j], lw=1.0)
        ax.plot(t, q[:, j], color=_COLOURS[j], lw=1.2, label=f"q{j + 1} {JOINT_LABELS[j]}")
    ax.set_ylabel("angle [deg]")
    load = "with the dummy arm" if result.get("load") == "dummy" else "without load"
    ax.set_title(
        f"Tracking, {result.get('profile', '')} profile, {load}: "
        "reference (dashed) and measured (solid)"
    )
    ax.legend(loc="upper right", fontsize=7, ncol=2)
    ax.grid(True, alpha=0.3)
    for j, row in enumerate(result["joints"]):
        axe = fig.add_subplot(grid[1 + j], sharex=ax)
        axe.plot(t, err_mrad[:, j], color=_COLOURS[j], lw=1.0)
        paper = row.get("paper_tracking_error_mrad_exp")
        if paper is not None:
            axe.axhline(paper, color="grey", ls="--", lw=0.9, label=f"paper exp. ±{paper:g}")
            axe.axhline(-paper, color="grey", ls="--", lw=0.9)
        axe.set_ylabel(f"e{j + 1} [mrad]")
        axe.text(
            0.01,
            0.85,
            f"max {row['tracking_error_mrad']:.1f} mrad (simulated)",
            transform=axe.transAxes,
            fontsize=7,
        )
        if paper is not None:
            axe.legend(loc="upper right", fontsize=7)
        axe.grid(True, alpha=0.3)
    axe.set_xlabel("time [s]")
    fig.tight_layout()
    return fig


def bandwidth_figure(
    frfs: dict[float, FrequencyResponse], paper: dict[float, tuple[float, float]]
) -> Figure:
    """Gain, phase and coherence per amplitude (smoothed over 40 bins a decade), with the
    paper's bandwidths ``paper[amplitude] = (-3 dB, -90 deg)`` in Hz marked as triangles in the
    amplitude's colour where its curves cross -3 dB and -90 deg."""
    plt = _pyplot()
    fig: Figure
    fig, axes = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    for amp, raw in frfs.items():
        frf = raw.log_smoothed(40)
        (line,) = axes[0].semilogx(frf.freqs_hz, frf.gain_db, label=f"{amp:g} Nm")
        axes[1].semilogx(frf.freqs_hz, frf.phase_deg, color=line.get_color())
        axes[2].semilogx(frf.freqs_hz, frf.coherence, color=line.get_color())
        marks = paper.get(float(amp))
        if marks is not None:
            axes[0].plot(marks[0], -3.0, "v", color=line.get_color(), ms=7, mec="black")
            axes[1].plot(marks[1], -90.0, "v", color=line.get_color(), ms=7, mec="black")
    axes[0].plot([], [], "v", color="white", mec="black", label="paper (Table III)")
    axes[0].axhline(-3, color="grey", lw=0.8, ls="--")
    axes[1].axhline(-90, color="grey", lw=0.8, ls="--")
    axes[1].set_ylim(-400, 45)
    axes[0].set_ylabel("gain [dB]")
    axes[1].set_ylabel("phase [deg]")
    axes[2].set_ylabel("coherence [-]")
    axes[2].set_xlabel("frequency [Hz]")
    axes[0].legend(loc="lower left", fontsize=8)
    axes[0].set_title("Locked motor: reference torque -> measured torque (PRBS)")
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    return fig


def gravity_figure(result: dict[str, Any]) -> Figure:
    """The vertical wrist force at each test pose, without and with compensation, as points
    with our mean +/- standard deviation, beside the paper's mean +/- standard deviation."""
    plt = _pyplot()
    fig: Figure
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    for x, label in ((0.0, "without"), (1.0, "with")):
        ours = result[label]
        per_pose = np.asarray(ours["per_pose_n"], dtype=float)
        jitter = np.linspace(-0.08, 0.08, per_pose.size) if per_pose.size > 1 else np.zeros(1)
        ax.scatter(x - 0.12 + jitter, per_pose, s=14, color="tab:blue", alpha=0.7)
        ax.errorbar(
            x - 0.12,
            ours["mean_n"],
            yerr=ours["std_n"],
            fmt="o",
            color="navy",
            capsize=5,
            label="simulated, per pose and mean ± sd" if x == 0.0 else None,
        )
        paper = result["paper"][label]
        ax.errorbar(
            x + 0.16,
            paper["mean_n"],
            yerr=paper["std_n"],
            fmt="s",
            color="tab:red",
            capsize=5,
            label="paper, mean ± sd" if x == 0.0 else None,
        )
    ticks, names = [0.0, 1.0], ["without compensation", "with compensation"]
    me = result.get("with_model_error")
    if me:
        x = 2.0
        values = np.asarray(me["per_seed_pose_n"], dtype=float)
        for k, row in enumerate(values):  # one column of dots per seed
            ax.scatter(
                np.full(row.size, x - 0.3 + 0.36 * k / max(1, len(values) - 1)), row,
                s=9, color="tab:green", alpha=0.6,
                label="simulated, per seed and pose" if k == 0 else None,
            )  # fmt: skip
        ax.errorbar(
            x - 0.12 + 0.06, me["mean_n"], yerr=me["std_n"], fmt="o", color="darkgreen",
            capsize=5, label="seeded model error, mean ± sd",
        )  # fmt: skip
        paper = result["paper"]["with"]
        ax.errorbar(
            x + 0.16, paper["mean_n"], yerr=paper["std_n"], fmt="s", color="tab:red", capsize=5
        )
        ticks.append(x)
        names.append(f"with, seeded model\nerror ({me['seeds']} seeds)")
    ax.axhline(0.0, color="grey", lw=0.8)
    ax.set_xticks(ticks, names)
    ax.set_xlim(-0.6, ticks[-1] + 0.6)
    ax.set_ylabel("vertical force at the wrist [N]")
    err = result.get("controller_mass_error")
    scales = (
        ", ".join(f"{k.replace('_', ' ')} x{v:g}" for k, v in err.items())
        if isinstance(err, dict)
        else ""
    )
    ax.set_title("Gravity test (Section V-D): force holding the wrist", fontsize=11, pad=16)
    if scales:
        ax.text(
            0.5, 1.01, f"with compensation, the controller's masses: {scales}",
            transform=ax.transAxes, ha="center", va="bottom", fontsize=7,
        )  # fmt: skip
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    return fig


def cycloid_figure(result: dict[str, Any]) -> Figure:
    """The moving joint's reference and measured angle, and its error with the paper's 7 %
    of the amplitude as a band."""
    plt = _pyplot()
    tr = _traces(result, "cycloid")
    j = int(result["joint"]) - 1
    t = tr["t_s"]
    fig: Figure
    fig, (ax, axe) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    ax.plot(t, np.rad2deg(tr["ref_q_rad"][:, j]), "--", color="black", lw=1.0, label="reference")
    ax.plot(t, np.rad2deg(tr["q_rad"][:, j]), color=_COLOURS[j], lw=1.2, label="measured")
    ax.set_ylabel(f"q{j + 1} [deg]")
    ax.set_title(
        f"Cycloid of {np.rad2deg(result['amplitude_rad']):.0f} deg on q{j + 1} "
        f"({JOINT_LABELS[j]}) at {result['max_velocity_rad_s']:g} rad/s peak"
    )
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(True, alpha=0.3)
    err_mrad = 1000.0 * (tr["ref_q_rad"][:, j] - tr["q_rad"][:, j])
    band = 10.0 * result["paper_max_tracking_error_pct"] * abs(result["amplitude_rad"])
    axe.axhline(band, color="grey", ls="--", lw=0.9, label=f"paper: ±7 % ({band:.0f} mrad)")
    axe.axhline(-band, color="grey", ls="--", lw=0.9)
    axe.plot(t, err_mrad, color=_COLOURS[j], lw=1.0)
    axe.set_ylabel("error [mrad]")
    axe.set_xlabel("time [s]")
    axe.text(
        0.01,
        0.85,
        f"max {result['max_tracking_error_mrad']:.1f} mrad "
        f"= {result['max_tracking_error_pct']:.1f} % (simulated)",
        transform=axe.transAxes,
        fontsize=8,
    )
    axe.legend(loc="upper right", fontsize=8)
    axe.grid(True, alpha=0.3)
    fig.tight_layout()
    return fig


#: Bar colours of the low and the high scale in :func:`sensitivity_figure`.
SENSITIVITY_COLOURS = ("tab:blue", "tab:orange")


def sensitivity_figure(result: dict[str, Any]) -> Figure:
    """One tornado panel per metric of a :func:`controller.design.sensitivity.sensitivity`
    result: a horizontal bar per parameter from 0 to its change in % at ``1 - delta`` (blue)
    and at ``1 + delta`` (orange), parameters sorted by their larger effect (largest on top).
    The two bars of a parameter sit side by side (low above high), so both show when they
    point the same way. A change that could not be measured (a tripped run, a nominal of 0) is
    drawn as no bar and marked "n/a"."""
    plt = _pyplot()
    metrics = result["metrics"]
    rows = result["parameters"]
    pct = round(100.0 * float(result["delta"]))
    ncols = 2 if len(metrics) > 1 else 1
    nrows = math.ceil(len(metrics) / ncols)
    height = 0.9 + max(1.4, 0.27 * len(rows))
    fig: Figure
    fig, axes = plt.subplots(nrows, ncols, figsize=(6.0 * ncols, height * nrows), squeeze=False)
    for k, metric in enumerate(metrics):
        ax = axes[k // ncols][k % ncols]
        name = metric["name"]

        def change(row: dict[str, Any], side: str, name: str = name) -> float | None:
            v = row[side]["change_pct"][name]
            return None if v is None else float(v)

        def effect(row: dict[str, Any]) -> float:
            vals = [abs(v) for v in (change(row, "low"), change(row, "high")) if v is not None]
            return max(vals, default=0.0)

        ordered = sorted(rows, key=effect)  # smallest first: barh draws bottom up
        y = np.arange(len(ordered))
        sides = (
            ("low", SENSITIVITY_COLOURS[0], "-", 0.18),
            ("high", SENSITIVITY_COLOURS[1], "+", -0.18),
        )
        for side, colour, sign, offset in sides:
            widths = [change(r, side) for r in ordered]
            ax.barh(
                y + offset,
                [0.0 if w is None else w for w in widths],
                height=0.36,
                color=colour,
                label=f"{sign}{pct} %",
                gid=f"sensitivity-{side}",
            )
            for yi, w in zip(y, widths, strict=True):
                if w is None:
                    ax.text(0.0, yi + offset, " n/a", va="center", fontsize=7)
        # Small effects stay small: the axis spans at least +/-1 %.
        lo, hi = ax.get_xlim()
        ax.set_xlim(min(lo, -1.0), max(hi, 1.0))
        ax.axvline(0.0, color="black", lw=0.8)
        ax.set_yticks(y, [r["name"] for r in ordered], fontsize=8)
        nominal = metric["nominal"]
        nominal_text = "n/a" if nominal is None else f"{nominal:.3g} {metric['unit']}"
        ax.set_title(f"{name}: {metric['description']}\n(nominal {nominal_text})", fontsize=9)
        ax.set_xlabel("change [%]", fontsize=8)
        ax.tick_params(axis="x", labelsize=8)
        ax.grid(True, axis="x", alpha=0.3)
        if k == 0:
            ax.legend(loc="lower right", fontsize=8)
    for k in range(len(metrics), nrows * ncols):
        axes[k // ncols][k % ncols].set_visible(False)
    fig.suptitle(
        f"Sensitivity of the predictions: each plant parameter x{1 - result['delta']:g} and "
        f"x{1 + result['delta']:g}, nominal controller",
        fontsize=11,
    )
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 1.0 - 0.35 / fig.get_figheight()))
    return fig


def save(fig: Figure, path: str) -> None:
    """Write ``fig`` to ``path`` (PNG) and release it."""
    plt = _pyplot()
    try:
        fig.savefig(path, dpi=110)
    finally:
        plt.close(fig)
