"""Where the dashboard's recordings go: a file, a spawned viewer, a web viewer, a viewer elsewhere.

    save        one .rrd per session in a directory (or one given file)
    spawn       a native Rerun viewer on this machine (needs a display)
    serve-web   the `rerun` program serves the web viewer and a gRPC proxy, bound to
                127.0.0.1 unless another --bind is given; open the printed address
    connect     a viewer (or proxy) elsewhere: rerun+http://HOST:PORT/proxy
    none        nothing (the service still consumes its messages)

A viewer that is missing or unreachable raises ViewerUnavailable with one line that says
what and why; the service then goes on without a viewer.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path
from typing import TYPE_CHECKING
from urllib.parse import quote, urlsplit

from taskpref.services.kit.defaults import DASHBOARDS_DIR

if TYPE_CHECKING:  # Rerun is imported when a recording is made: the options come first
    import rerun as rr
    import rerun.blueprint as rrb

__all__ = [
    "MODES",
    "DEFAULT_GRPC_PORT",
    "DEFAULT_WEB_PORT",
    "ViewerUnavailable",
    "ViewerOptions",
    "Viewer",
    "check_url",
    "session_file",
    "open_viewer",
    "rerun_program",
]

log = logging.getLogger("taskpref.dashboard")

MODES = ("save", "spawn", "serve-web", "connect", "none")
DEFAULT_GRPC_PORT = 9876
DEFAULT_WEB_PORT = 9090
DEFAULT_BIND = "127.0.0.1"
_SCHEMES = ("rerun", "rerun+http", "rerun+https")
_READY_TIMEOUT_S = 20.0


class ViewerUnavailable(RuntimeError):
    """The chosen viewer cannot be reached or started; the message is one line."""


@dataclass(frozen=True)
class ViewerOptions:
    """mode: one of MODES. out: the .rrd file or directory (save). url: connect's address.
    bind/grpc_port/web_port: serve-web's (and spawn's port)."""

    mode: str = "save"
    out: Path = DASHBOARDS_DIR
    url: str = f"rerun+http://127.0.0.1:{DEFAULT_GRPC_PORT}/proxy"
    bind: str = DEFAULT_BIND
    grpc_port: int = DEFAULT_GRPC_PORT
    web_port: int = DEFAULT_WEB_PORT
    application_id: str = "taskpref"

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"dashboard mode must be one of {', '.join(MODES)},"
                             f" got {self.mode!r}")
        for name in ("grpc_port", "web_port"):
            if not 0 < getattr(self, name) < 65536:
                raise ValueError(f"--{name.replace('_', '-')} {getattr(self, name)}: not a port")
        if self.mode == "connect":
            check_url(self.url)


def check_url(url: str) -> tuple[str, int]:
    """(host, port) of a rerun+http://HOST:PORT/proxy address; ValueError says what is wrong."""
    parts = urlsplit(url)
    if parts.scheme not in _SCHEMES or parts.path != "/proxy" or not parts.hostname:
        raise ValueError(
            f"viewer address {url!r}: expected rerun+http://HOST:PORT/proxy"
            f" (scheme {', '.join(_SCHEMES)}, path /proxy)")
    try:
        port = parts.port
    except ValueError:
        raise ValueError(f"viewer address {url!r}: the port is not a number 1-65535") from None
    default = 443 if parts.scheme == "rerun+https" else DEFAULT_GRPC_PORT
    return parts.hostname, port or default


def _reachable(host: str, port: int, timeout_s: float = 2.0) -> str | None:
    """None if a TCP connection to host:port opens, else why not."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return None
    except OSError as exc:
        return exc.strerror or str(exc)


class Viewer:
    """Makes one RecordingStream per session, all going to the chosen place."""

    def __init__(self, options: ViewerOptions, url: str | None = None,
                 process: subprocess.Popen | None = None):
        self.options = options
        self.url = url  # where the recordings are streamed (spawn, serve-web, connect)
        self.process = process  # serve-web's `rerun` program
        self._recordings: list[rr.RecordingStream] = []

    def recording(self, session: str, *, out: Path | None = None, partial: bool = False,
                  layout: rrb.Blueprint | None = None) -> rr.RecordingStream | None:
        """A new recording of `session`, its blueprint (`layout`, else the default one)
        sent, streaming to the viewer (or into `out`, or the save directory's file of the
        session); None in mode "none". partial: the session was not received from its
        start, so its file is a new `<session>.partial[.n].rrd` that replaces nothing."""
        import rerun as rr

        from .layout import blueprint

        o = self.options
        if o.mode == "none" and out is None:
            return None
        layout = layout if layout is not None else blueprint()
        rec = rr.RecordingStream(o.application_id, recording_id=session)
        # The wall clock is the panels' "time" (received, or recorded): not the SDK's own
        # log_time, which offline would be the moment of the conversion.
        rec.set_log_time_enabled(False)
        rec.set_log_tick_enabled(False)
        rec.send_recording_name(session)
        if o.mode == "save" or out is not None:
            path = out if out is not None else session_file(o.out, session, partial)
            path.parent.mkdir(parents=True, exist_ok=True)
            rec.save(path, default_blueprint=layout)
            log.info("dashboard: session %s into %s%s", session, path,
                     " (joined midway)" if partial else "")
        else:
            rec.connect_grpc(self.url, default_blueprint=layout)
        self._recordings.append(rec)
        return rec

    def has_whole(self, session: str) -> bool:
        """Whether the save directory holds a whole recording of `session` already."""
        o = self.options
        return o.mode == "save" and session_file(o.out, session, False).is_file()

    def close(self) -> None:
        """Flush and close every recording (a saved .rrd gets its footer), then stop the
        served viewer."""
        for rec in self._recordings:
            with contextlib.suppress(Exception):
                rec.flush(timeout_sec=5.0)
            rec.disconnect()
        self._recordings.clear()
        if self.process is not None:
            _stop_group(self.process)

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def session_file(directory: Path, session: str, partial: bool) -> Path:
    """Where a session's .rrd goes: `<session>.rrd` for a session received from its start
    (an earlier file of that name is replaced); for one joined midway the first free
    `<session>.partial.rrd`, `<session>.partial.2.rrd`, ..., so a stub never replaces a
    whole recording."""
    if not partial:
        return directory / f"{session}.rrd"
    path, n = directory / f"{session}.partial.rrd", 1
    while path.exists():
        n += 1
        path = directory / f"{session}.partial.{n}.rrd"
    return path


def open_viewer(options: ViewerOptions) -> Viewer:
    """The viewer of `options`, checked: ViewerUnavailable (one line) if it cannot be used."""
    mode = options.mode
    if mode in ("save", "none"):
        return Viewer(options)
    if mode == "connect":
        host, port = check_url(options.url)
        why = _reachable(host, port)
        if why is not None:
            raise ViewerUnavailable(f"no Rerun viewer at {options.url}: {why}")
        return Viewer(options, options.url)
    if mode == "spawn":
        return Viewer(options, _spawn(options))
    return _serve_web(options)


def rerun_program() -> str:
    """The `rerun` viewer binary of the installed rerun-sdk (its rerun_cli package), else the
    `rerun` on PATH. The binary itself, not the `rerun` script that runs it as a child: a
    process stopped by its pid must be the one that listens."""
    try:
        binary = files("rerun_cli") / "rerun"
        if isinstance(binary, Path) and binary.is_file():
            return str(binary)
    except ModuleNotFoundError:
        pass
    found = shutil.which("rerun")
    if found is None:
        raise ViewerUnavailable("the rerun program is not installed (pip install rerun-sdk)")
    return found


def _spawn(options: ViewerOptions) -> str:
    if sys.platform.startswith("linux") and not (
            os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ViewerUnavailable(
            "cannot spawn a Rerun viewer: no display (DISPLAY and WAYLAND_DISPLAY are unset);"
            " use --dashboard serve-web or save")
    url = f"rerun+http://127.0.0.1:{options.grpc_port}/proxy"
    if _reachable("127.0.0.1", options.grpc_port) is None:
        log.info("dashboard: a Rerun viewer is already listening at %s", url)
        return url
    import rerun as rr

    # rr.spawn ignores the call without an enabled recording to go with it (there is no
    # global one here): this one streams nothing (connect=False) and is dropped at once.
    starter = rr.RecordingStream(options.application_id, send_properties=False)
    try:
        rr.spawn(port=options.grpc_port, connect=False, executable_path=rerun_program(),
                 recording=starter)
    except Exception as exc:  # the binding raises plain RuntimeErrors with the reason
        raise ViewerUnavailable(f"cannot spawn a Rerun viewer: {_first_line(exc)}") from None
    why = _reachable("127.0.0.1", options.grpc_port)
    if why is not None:
        raise ViewerUnavailable(f"the spawned Rerun viewer is not listening at {url}: {why}")
    return url


def _first_line(exc: Exception) -> str:
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return lines[0] if lines else type(exc).__name__


def _serve_web(options: ViewerOptions) -> Viewer:
    """`rerun --serve-web` as a child process bound to options.bind (the SDK's own web
    server listens on every interface, so it is not used)."""
    argv = [rerun_program(), "--serve-web", "--bind", options.bind,
            "--port", str(options.grpc_port), "--web-viewer-port", str(options.web_port),
            "--hide-welcome-screen"]
    for port in (options.grpc_port, options.web_port):
        if _reachable(_local(options.bind), port, 0.5) is None:
            raise ViewerUnavailable(f"cannot serve the web viewer: port {port} on"
                                    f" {options.bind} is already in use")
    env = dict(os.environ, RERUN_APP_ONLY="true")  # no analytics prompt from a child
    with tempfile.TemporaryFile() as errors:
        process = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                   stderr=errors, env=env, start_new_session=True)
        host = _local(options.bind)
        if not _wait_listening(process, host, options.grpc_port):
            raise ViewerUnavailable(
                f"the web viewer did not start: {_stop(process, errors) or 'no answer'}")
    url = f"rerun+http://{host}:{options.grpc_port}/proxy"
    log.info("dashboard: web viewer at http://%s:%d/?url=%s", host, options.web_port,
             quote(url, safe=""))
    return Viewer(options, url, process)


def _local(bind: str) -> str:
    """The address to reach a server bound to `bind` from this machine."""
    return "127.0.0.1" if bind in ("0.0.0.0", "::", "") else bind


def _wait_listening(process: subprocess.Popen, host: str, port: int) -> bool:
    """Until the child accepts connections (True) or exits (False), at most 20 s."""
    import time

    deadline = time.monotonic() + _READY_TIMEOUT_S
    while time.monotonic() < deadline:
        if process.poll() is not None:
            return False
        if _reachable(host, port, 0.5) is None:
            return True
        time.sleep(0.1)  # polling a port: the child offers no other readiness signal
    return False


def _stop_group(process: subprocess.Popen) -> None:
    """SIGTERM to the child's own process group (it was started in a new session, so the
    group is the child and whatever it started), SIGKILL after 5 s."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, sig)
        try:
            process.wait(timeout=5.0)
            return
        except subprocess.TimeoutExpired:
            continue


def _stop(process: subprocess.Popen, errors) -> str:
    """Stop the child; the last line it wrote to `errors`."""
    _stop_group(process)
    errors.seek(0)
    text = errors.read().decode(errors="replace")
    lines = [line for line in text.splitlines() if line.strip()]
    return lines[-1] if lines else ""
