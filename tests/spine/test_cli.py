"""The CLI as users run it: the console script, real processes, exit codes."""
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from schemas.events import RatingSubmitted, TaskRequested

STEERPOSER = str(Path(sys.executable).parent / "steerposer")  # the venv's console script


def steerposer(*args, timeout=60):
    return subprocess.run([STEERPOSER, *args], capture_output=True, text=True,
                          timeout=timeout, env=os.environ.copy())


@pytest.mark.parametrize("argv", [["bogus"], ["query"], ["replay", "--type", "nope"],
                                  ["replay", "--since", "yesterday"], ["up", "--only", "nope"]])
def test_bad_arguments_exit_2_with_a_message(zenoh_router, argv):
    r = steerposer(*argv)
    assert r.returncode == 2, r
    assert r.stderr.strip()


@pytest.mark.parametrize("verb", [["up"], ["status"]])
def test_a_malformed_setting_is_one_line_and_exit_2(data_dir, monkeypatch, verb):
    monkeypatch.setenv("STEERPOSER_ZENOH_LISTEN", "[")          # not JSON, not endpoints
    r = steerposer(*verb)
    assert r.returncode == 2, r
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "bad settings: STEERPOSER_ZENOH_LISTEN:" in r.stderr
    assert not (data_dir / "log").exists()         # `up` started nothing


def test_query_without_the_log_says_so(zenoh_router):
    r = steerposer("query", "select 1")
    assert r.returncode == 1
    assert "event_log is not running" in r.stderr


def test_status_query_and_replay(bus, service):
    service("event_log", alive="event_log", bus=bus)
    task = TaskRequested(source="test", user_id="sammy", instruction="grab me a snack")
    bus.publish(task)
    bus.publish(RatingSubmitted(source="test", user_id="sammy", episode_id=task.episode_id,
                                score=1))
    assert bus.flush(10)

    r = steerposer("status", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["services"]["event_log"] == "alive"

    r = steerposer("query", "select type, user_id from events order by seq", "--json")
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout)["rows"]
    assert rows == [{"type": "task_requested", "user_id": "sammy"},
                    {"type": "rating_submitted", "user_id": "sammy"}]

    r = steerposer("query", "select count(*) as n from events")
    assert r.returncode == 0 and "1 row(s)" in r.stdout and "2" in r.stdout

    r = steerposer("query", "delete from events")
    assert r.returncode == 1 and "only read queries" in r.stderr

    r = steerposer("replay", "--episode", task.episode_id, "--json")
    assert r.returncode == 0, r.stderr
    assert [e["type"] for e in json.loads(r.stdout)["events"]] == ["task_requested",
                                                                    "rating_submitted"]
    r = steerposer("replay", "--type", "rating_submitted")
    assert r.returncode == 0 and "1 event(s)" in r.stdout
    assert "like" in r.stdout                           # the "what" column: the score
    r = steerposer("replay", "--type", "task_requested")
    assert r.returncode == 0 and '"grab me a snack"' in r.stdout

    r = steerposer("health", "event_log")               # compose's healthcheck
    assert r.returncode == 0 and "event_log is alive" in r.stdout


def test_up_starts_router_and_log_and_stops_on_ctrl_c(data_dir, monkeypatch):
    import signal

    from tests.conftest import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "STEERPOSER_ZENOH_ROUTER": endpoint}
    up = subprocess.Popen([STEERPOSER, "up", "--only", "event_log"], env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        ok = False
        for _ in range(100):
            r = subprocess.run([STEERPOSER, "status", "--json"], capture_output=True,
                               text=True, env=env)
            if r.returncode == 0 and json.loads(r.stdout)["services"]["event_log"] == "alive":
                ok = True
                break
            time.sleep(0.2)
        assert ok, "event_log never came up"
    finally:
        up.send_signal(signal.SIGINT)
        out, _ = up.communicate(timeout=30)
    assert up.returncode == 0, out
    assert "starting a Zenoh router" in out and "up: stopped" in out


def test_up_restarts_a_service_that_dies_and_status_says_so(data_dir):
    import signal

    from tests.conftest import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "STEERPOSER_ZENOH_ROUTER": endpoint}

    def status():
        r = subprocess.run([STEERPOSER, "status", "--json"], capture_output=True, text=True,
                           env=env)
        return json.loads(r.stdout) if r.returncode == 0 else None

    def wait_for(check, what, timeout=30.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            s = status()
            if s and check(s):
                return s
            time.sleep(0.2)
        raise AssertionError(f"{what}: {status()}")

    up = subprocess.Popen([STEERPOSER, "up", "--only", "event_log"], env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        s = wait_for(lambda s: s["services"]["event_log"] == "alive" and s["up"],
                     "event_log never came up under up")
        log = next(p for p in s["up"]["processes"] if p["name"] == "event_log")
        assert log["state"] == "running" and log["restarts"] == 0
        os.kill(log["pid"], signal.SIGKILL)
        s = wait_for(lambda s: s["services"]["event_log"] == "alive" and any(
            p["name"] == "event_log" and p["restarts"] == 1 and p["state"] == "running"
            for p in s["up"]["processes"]), "event_log was not restarted")
        again = next(p for p in s["up"]["processes"] if p["name"] == "event_log")
        assert again["pid"] != log["pid"] and again["last_exit"] == -signal.SIGKILL
        r = subprocess.run([STEERPOSER, "status"], capture_output=True, text=True, env=env)
        assert "restarted 1x" in r.stdout, r.stdout
    finally:
        up.send_signal(signal.SIGINT)
        out, _ = up.communicate(timeout=30)
    assert up.returncode == 0, out
    assert "event_log exited with -9" in out and "restarted event_log" in out, out


def test_supervisor_does_not_restart_a_service_that_refused_its_settings():
    import io
    import os
    import sys

    from steerposer.supervisor import Supervisor

    out = io.StringIO()
    sup = Supervisor(base_delay=0.01, max_delay=0.05, max_quick_restarts=5, out=out)
    bad = sup.start("calibrator", [sys.executable, "-m", "services.calibrator"],
                    env={**os.environ, "STEERPOSER_CALIBRATOR_EPS": "-1"})
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and bad.state != "failed":
        sup.poll()
        time.sleep(0.02)
    st = {p.name: p for p in sup.status().processes}
    assert st["calibrator"].state == "failed" and st["calibrator"].restarts == 0
    assert st["calibrator"].last_exit == 2
    assert "refused its settings or arguments" in out.getvalue(), out.getvalue()
    sup.stop()


def test_supervisor_leaves_a_service_down_that_keeps_exiting_at_once():
    import io
    import sys

    from steerposer.supervisor import Supervisor

    out = io.StringIO()
    sup = Supervisor(base_delay=0.01, max_delay=0.05, max_quick_restarts=2, out=out)
    sup.start("broken", [sys.executable, "-c", "raise SystemExit(3)"])
    steady = sup.start("steady", [sys.executable, "-c", "import time; time.sleep(30)"])
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and sup.items[0].state != "failed":
        sup.poll()
        time.sleep(0.02)
    st = {p.name: p for p in sup.status().processes}
    assert st["broken"].state == "failed" and st["broken"].restarts == 2
    assert st["broken"].last_exit == 3
    assert st["steady"].state == "running" and steady.proc.poll() is None
    assert "leaving it down" in out.getvalue()
    sup.stop()
    assert steady.proc.poll() is not None


def test_a_sigterm_stops_what_a_command_started(data_dir, tmp_path):
    """`kill` or `timeout` of a command that started services (eval, demo) stops them,
    as a Ctrl-C does, rather than leaving them running in their own session."""
    import signal

    from tests.conftest import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "STEERPOSER_ZENOH_ROUTER": endpoint}
    script = tmp_path / "holds_a_stack.py"
    script.write_text(
        "import time\n"
        "from steerposer.stack import ServiceStack\n"
        "try:\n"
        "    with ServiceStack(['event_log']) as stack:\n"
        "        print('up', stack.proc.pid, flush=True)\n"
        "        time.sleep(120)\n"
        "except KeyboardInterrupt:\n"
        "    print('interrupted', flush=True)\n")
    holder = subprocess.Popen([sys.executable, str(script)], env=env, cwd=Path(__file__).parents[2],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = holder.stdout.readline()
        while line and not line.startswith("up "):
            line = holder.stdout.readline()
        assert line.startswith("up "), "the stack never came up"
        up_pid = int(line.split()[1])
        os.kill(up_pid, 0)                       # `steerposer up` runs
        holder.send_signal(signal.SIGTERM)
        out, _ = holder.communicate(timeout=60)
    finally:
        if holder.poll() is None:
            holder.kill()
    assert holder.returncode == 0 and "interrupted" in out, out
    with pytest.raises(ProcessLookupError):      # and was stopped, with its group
        os.killpg(up_pid, 0)
