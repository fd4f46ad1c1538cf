"""``foldloop up``'s supervisor with tiny child commands: prefixed output, restarts with backoff
and giving up, and every child stopped on SIGTERM (nothing left running)."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from foldloop.up import Child, Supervisor, UpConfig, children


def python(code: str) -> list[str]:
    return [sys.executable, "-c", textwrap.dedent(code)]


def test_output_is_prefixed_and_a_child_that_exits_0_is_not_restarted() -> None:
    out = io.StringIO()
    supervisor = Supervisor([Child("short", python("print('hello'); print('world')")),
                             Child("longer-name", python("import sys; print('oops', file=sys.stderr)"))], out=out)
    assert supervisor.run() == 0
    lines = out.getvalue().splitlines()
    assert "short       | hello" in lines and "short       | world" in lines
    assert "longer-name | oops" in lines  # stderr too
    assert sum("started short" in line for line in lines) == 1 and "up          | short finished" in lines


def test_a_crashing_child_is_restarted_with_backoff_then_given_up_on() -> None:
    out = io.StringIO()
    crash = Child("crash", python("print('cannot open the database'); raise SystemExit(3)"))
    supervisor = Supervisor([crash], max_restarts=2, backoff=0.2, out=out)
    start = time.monotonic()
    assert supervisor.run() == 1
    elapsed = time.monotonic() - start
    text = out.getvalue()
    assert text.count("started crash") == 3
    assert "crash exited with code 3; restart 1/2 in 0.2 s" in text and "restart 2/2 in 0.4 s" in text
    assert elapsed >= 0.2 + 0.4  # backoff 0.2 s, then 0.4 s
    assert supervisor.gave_up == ["crash"]
    assert "giving up on crash: it exited with code 3 3 times in a row; its last lines: cannot open the database" in text


def test_names_must_differ() -> None:
    with pytest.raises(ValueError, match="must differ"):
        Supervisor([Child("a", ["true"]), Child("a", ["true"])])


def alive(pid: int) -> bool:
    """Whether a process with this id exists (shared with tests/test_loop.py)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_sigterm_stops_every_child_even_one_that_ignores_ctrl_c(tmp_path) -> None:
    sleeper = "import os, time; print('pid', os.getpid(), flush=True); time.sleep(120)"
    stubborn = ("import os, signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); "
                "print('pid', os.getpid(), flush=True); time.sleep(120)")
    script = f"""
        import sys
        from foldloop.up import Child, Supervisor, install_stop_signals
        supervisor = Supervisor([Child("sleeper", [sys.executable, "-c", {sleeper!r}]),
                                 Child("stubborn", [sys.executable, "-c", {stubborn!r}])], grace=1.0)
        install_stop_signals(supervisor.stop)
        sys.exit(supervisor.run())
    """
    process = subprocess.Popen(python(script), stdout=subprocess.PIPE, text=True, cwd=os.getcwd())
    pids: list[int] = []
    try:
        assert process.stdout is not None
        deadline = time.monotonic() + 60
        while len(pids) < 2 and time.monotonic() < deadline:
            line = process.stdout.readline()
            if "| pid " in line:
                pids.append(int(line.rsplit(" ", 1)[1]))
        assert len(pids) == 2 and all(alive(pid) for pid in pids)
        process.send_signal(signal.SIGTERM)
        rest, _ = process.communicate(timeout=30)
        assert process.returncode == 0
        assert "stopping sleeper, stubborn (SIGINT)" in rest and "stopping stubborn (SIGTERM)" in rest
        assert not any(alive(pid) for pid in pids)
    finally:  # a failing run leaves nothing behind either
        for pid in [process.pid, *pids]:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)
        process.wait()


def test_the_system_is_the_same_commands_a_lab_runs_with_the_token_kept_out_of_argv() -> None:
    listed = children(UpConfig(workers=2, port=5050), "secret-token")
    assert [child.name for child in listed] == ["web", "worker-0", "worker-1", "learner", "annotator"]
    assert listed[0].argv[-6:] == ["--host", "127.0.0.1", "--port", "5050", "--viser-port", "8080"]
    assert listed[1].argv[-2:] == ["--backend", "sim"] and listed[3].argv[-1] == "long_sleeve"
    annotator = listed[-1]
    assert annotator.argv[-3:] == ["annotate-sim", "--url", "http://127.0.0.1:5050"]
    assert annotator.env == {"FOLDLOOP_API_TOKEN": "secret-token"}
    assert all("secret-token" not in " ".join(child.argv) for child in listed)
    assert [child.name for child in children(UpConfig(workers=0))] == ["web", "learner"]
    extra = children(UpConfig(worker_args=["--max-steps", "3"], learner_args=["--min-new", "2"]))
    assert extra[1].argv[-2:] == ["--max-steps", "3"] and extra[2].argv[-2:] == ["--min-new", "2"]


def test_a_client_child_starts_only_once_its_server_accepts_connections() -> None:
    import socket
    import threading

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    out = io.StringIO()
    supervisor = Supervisor([Child("client", python("print('connected')"), wait_for=("127.0.0.1", port))], out=out)
    runner = threading.Thread(target=supervisor.run)
    runner.start()
    time.sleep(1.0)
    assert "started client" not in out.getvalue()  # nothing listens yet: not started, not a crash
    with socket.socket() as server:
        server.bind(("127.0.0.1", port))
        server.listen()
        runner.join(timeout=30)
    assert "client | connected" in out.getvalue() and supervisor.gave_up == []


def test_children_are_stopped_even_when_the_output_is_gone() -> None:
    import threading

    out = io.StringIO()
    supervisor = Supervisor([Child("sleeper", python("import time; time.sleep(120)"))], out=out, grace=1.0)
    runner = threading.Thread(target=supervisor.run)
    runner.start()
    deadline = time.monotonic() + 30
    while supervisor.running[0].process is None and time.monotonic() < deadline:
        time.sleep(0.05)
    process = supervisor.running[0].process
    assert process is not None
    try:
        out.close()  # as when the terminal or the pipe reading ``foldloop up`` goes away
        supervisor.stop()
        runner.join(timeout=30)
        assert not runner.is_alive() and process.poll() is not None
    finally:
        if process.poll() is None:  # a failing run leaves nothing behind either
            process.kill()
