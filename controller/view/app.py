"""The viewer process: ``limpact view --station S --port P [--host 127.0.0.1] [--scene FILE]``.

It serves viser's page and WebSocket on ``127.0.0.1:P`` only (any other host is refused: the
page has no login of its own; the server proxies it at ``/viewer/`` for logged-in users), and
updates the scene at up to ``--rate`` Hz (default 60) from the live link or, in mode
``replay``, from a recording with a timeline slider, play/pause and a speed choice. It re-reads
the scene file (controller/view/config.py) when it changes. ``--stats`` prints one JSON line
every 5 s: scene updates per second and the process's CPU use.

Exit codes: 0 on SIGTERM/SIGINT, 2 for a bad argument, 1 if the port cannot be had.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

__all__ = ["ALLOWED_HOSTS", "SPEEDS", "add_arguments", "main", "run"]

ALLOWED_HOSTS = ("127.0.0.1",)
SPEEDS = ("0.25x", "0.5x", "1x", "2x", "4x")
_STATION_HELP = "the station whose link to watch (default: default)"


class _Parser(argparse.ArgumentParser):
    """A bad argument is one line on stderr and exit code 2 (as controller.cli.Parser)."""

    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"limpact view: error: {message}\n")
        raise SystemExit(2)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``limpact view``."""
    parser.add_argument("--station", default="default", help=_STATION_HELP)
    parser.add_argument("--port", type=int, required=True, help="TCP port (1024-65535)")
    parser.add_argument(
        "--host", default="127.0.0.1", help="address to bind; only 127.0.0.1 is allowed"
    )
    parser.add_argument("--scene", type=Path, default=None, help="the scene file (scene.json)")
    parser.add_argument("--rate", type=float, default=60.0, help="scene updates per s (1-60)")
    parser.add_argument("--stats", action="store_true", help="print figures every 5 s")


def _refuse(message: str) -> int:
    sys.stderr.write(f"limpact view: error: {message}\n")
    return 2


def run(args: argparse.Namespace) -> int:
    """Run the viewer until SIGTERM or SIGINT."""
    if args.host not in ALLOWED_HOSTS:
        return _refuse(
            f"--host {args.host!r} is not allowed; allowed: {', '.join(ALLOWED_HOSTS)} (the "
            "view has no login of its own: the server proxies it to logged-in users)"
        )
    if not 1024 <= args.port <= 65535:
        return _refuse(f"--port {args.port} is out of range; allowed: 1024-65535")
    if not 1.0 <= args.rate <= 60.0:
        return _refuse(f"--rate {args.rate:g} is out of range; allowed: 1-60 updates per s")
    from controller.rt.link import check_station

    try:
        check_station(args.station)
    except ValueError as exc:
        return _refuse(str(exc))
    return _Viewer(args).loop()


class _Viewer:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.stop = False

    def loop(self) -> int:
        import viser

        from controller.view.config import SceneConfig, SceneFileError, read_scene
        from controller.view.scene import StationScene
        from controller.view.sources import LiveSource, Recording, read_recording

        args = self.args
        server = viser.ViserServer(host=args.host, port=args.port, verbose=False)
        if server.get_port() != args.port:
            server.stop()
            sys.stderr.write(f"limpact view: error: port {args.port} is taken\n")
            return 1
        server.gui.configure_theme(
            control_layout="floating", control_width="small", show_logo=False
        )
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: setattr(self, "stop", True))
        scene = StationScene(server)
        live = LiveSource(args.station)
        gui = _ReplayControls(server)
        config = SceneConfig()
        scene.build(config)
        recording: Recording | None = None
        scene_key: tuple[int, int] | None = None
        period = 1.0 / args.rate
        updates = 0
        stats_t, stats_cpu, stats_updates = time.monotonic(), time.process_time(), 0
        next_check = 0.0
        print(
            f"limpact view: station {args.station} at http://{args.host}:{args.port}/", flush=True
        )
        while not self.stop:
            t0 = time.monotonic()
            if t0 >= next_check and args.scene is not None:
                next_check = t0 + 0.5
                key = _file_key(args.scene)
                if key != scene_key:
                    scene_key = key
                    try:
                        new = read_scene(args.scene)
                        rec = read_recording(new.recording) if new.recording else None
                    except (SceneFileError, OSError, ValueError) as exc:
                        scene.set_status(f"scene file refused: {exc}", "STALE")
                    else:
                        config, recording = new, rec
                        scene.build(config)
                        gui.show(recording)
            frame = None
            if config.mode == "replay" and recording is not None:
                frame = recording.frame_at(gui.advance(t0))
                if frame is not None:
                    scene.set_status(f"REPLAY {frame.state_text()}", _kind(frame))
            else:
                why = live.status()
                frame = live.newest() if why is None else None
                if why is not None:
                    scene.set_status(why, "STALE")
                elif frame is not None:
                    scene.set_status(frame.state_text(), _kind(frame))
            if frame is not None and server.get_clients() and scene.show(frame):
                updates += 1
            if args.stats and t0 - stats_t >= 5.0:
                cpu = time.process_time()
                print(
                    json.dumps(
                        {
                            "updates_per_s": round((updates - stats_updates) / (t0 - stats_t), 1),
                            "cpu_pct": round(100 * (cpu - stats_cpu) / (t0 - stats_t), 1),
                            "clients": len(server.get_clients()),
                        }
                    ),
                    flush=True,
                )
                stats_t, stats_cpu, stats_updates = t0, cpu, updates
            time.sleep(max(period - (time.monotonic() - t0), 0.001))
        live.close()
        server.stop()
        return 0


def _kind(frame: Any) -> str:
    text: str = frame.state_text()
    return "OK" if text.startswith("OK") else text.split(":")[0].split(" ")[0]


def _file_key(path: Path) -> tuple[int, int] | None:
    try:
        st = path.stat()
    except OSError:
        return None
    return (st.st_mtime_ns, st.st_size)


class _ReplayControls:
    """The timeline slider, play/pause and the speed of a replay (hidden in live mode)."""

    def __init__(self, server: Any) -> None:
        gui = server.gui
        self.folder = gui.add_folder("Replay")
        with self.folder:
            self.slider = gui.add_slider("time (s)", min=0.0, max=1.0, step=0.01, initial_value=0)
            self.play = gui.add_button("pause")
            self.speed = gui.add_dropdown("speed", SPEEDS, initial_value="1x")
        self.folder.visible = False
        self.playing = True
        self.t_s = 0.0
        self.duration_s = 0.0
        self._last = time.monotonic()
        self._set_by_us = 0.0
        self._last_push = 0.0

        self.play.on_click(self._toggle)
        self.slider.on_update(self._scrubbed)

    def _toggle(self, _: Any) -> None:
        self.playing = not self.playing
        self.play.label = "pause" if self.playing else "play"

    def _scrubbed(self, _: Any) -> None:
        if abs(float(self.slider.value) - self._set_by_us) > 1e-6:
            self.t_s = float(self.slider.value)  # the user scrubbed

    def show(self, recording: Any) -> None:
        self.folder.visible = recording is not None
        if recording is not None:
            self.duration_s = max(recording.duration_s, 0.01)
            self.slider.max = round(self.duration_s, 2)
            self.t_s = 0.0
            self._last = time.monotonic()
            self.playing = True
            self.play.label = "pause"

    def advance(self, now: float) -> float:
        dt = min(now - self._last, 0.1)  # a stall (or the first call) never jumps ahead
        self._last = now
        if self.playing:
            self.t_s += dt * float(str(self.speed.value).rstrip("x"))
            if self.t_s >= self.duration_s:
                self.t_s = self.duration_s
                self.playing = False
                self.play.label = "play"
        if now - self._last_push >= 0.1:  # the slider follows at 10 Hz
            self._last_push = now
            self._set_by_us = round(self.t_s, 2)
            self.slider.value = self._set_by_us
        return self.t_s


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m controller.view``."""
    parser = _Parser(prog="limpact view", description="The 3D view of a station (viser).")
    add_arguments(parser)
    return run(parser.parse_args(argv))
