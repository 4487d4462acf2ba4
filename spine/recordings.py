"""What every process that writes Rerun recordings shares.

The sim and the planner each write ``<data_dir>/recordings/<episode>.<service>.rrd``
under one application id and the episode's id as recording id, so a viewer merges the
two files of an episode. :class:`WebViewer` is the local web viewer both can stream to
(``--serve``).
"""
from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

#: One application for every process's recordings: the viewer merges them by episode.
APPLICATION_ID = "steerposer"


def tag_robot(stream, episode_id: str, robot_id: str) -> None:
    """Say in a recording which robot it is of: the recording's name ("<episode> on
    <robot>") and a ``robot`` property (``id``), the same in the sim's and the planner's
    file of an episode."""
    import rerun as rr

    stream.send_recording_name(f"{episode_id} on {robot_id}")
    stream.send_property("robot", rr.AnyValues(id=robot_id))


class WebViewer:
    """``rerun --serve-web`` on 127.0.0.1, as a child process; recordings stream to ``url``.

    The Rerun CLI rather than ``rr.serve_grpc``: the SDK's servers bind every interface,
    the CLI takes ``--bind``. The browser opens ``http://127.0.0.1:<web_port>``.
    """

    def __init__(self, web_port: int = 9090, grpc_port: int | None = None):
        if grpc_port is None:
            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                grpc_port = s.getsockname()[1]
        self.url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        self.web_url = f"http://127.0.0.1:{web_port}/?url={self.url}"
        self.proc = subprocess.Popen(
            [_rerun_executable(), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port),
             "--web-viewer-port", str(web_port)],
            env={**os.environ, "RERUN_TELEMETRY_ENABLED": "false"})

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                # It may linger for connected viewers; this is our own child.
                self.proc.kill()
                self.proc.wait(5)


def _rerun_executable() -> str:
    """The rerun binary itself: the ``rerun`` script on PATH is a Python wrapper whose
    child would outlive a terminate() of the wrapper."""
    try:
        import rerun_cli
        binary = Path(rerun_cli.__file__).parent / "rerun"
        if binary.is_file():
            return str(binary)
    except ImportError:
        pass
    return shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
