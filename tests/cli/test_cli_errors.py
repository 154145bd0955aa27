"""Another user's daemon: one line and exit 2, never a traceback (issue 14, item 4).

Before: ``slicerd status`` as another user fell back to reading the job store in
the daemon's 0700 work folder and died with a PermissionError traceback; a client
the daemon refused by uid died with a ConnectionResetError traceback.

The other user is ``nobody``, reached with ``os.setuid`` in a child when the
tests run as root. The child imports the command line first and then drops to
nobody (the interpreter may live where nobody cannot read, e.g. under /root),
so everything it does to the daemon's folders it does as nobody. The refusal by
uid also runs as any user, with the real control server told that the client's
uid is someone else's.
"""

import json
import os
import pwd
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from conftest import REPO
from daemon.cli import main
from daemon.control import ControlServer
from daemon.job_store import JobStore


def _nobody():
    try:
        return pwd.getpwnam("nobody")
    except KeyError:
        return None


NOBODY = _nobody()
as_another_user = pytest.mark.skipif(
    os.geteuid() != 0 or NOBODY is None,
    reason="needs root (to run a child as the user 'nobody') and a 'nobody' user; the refusal "
           "by uid is still tested in-process below")


@pytest.fixture
def shared_base():
    """A folder every user may enter (pytest's tmp_path is 0700 under root)."""
    base = Path(tempfile.mkdtemp(prefix="slicerd-users-"))
    base.chmod(0o755)
    yield base
    subprocess.run(["rm", "-rf", str(base)], check=False)


def _settings(base: Path, socket_path: Path | None = None) -> list[str]:
    sets = [f"daemon.work_dir={base / 'work'}", f"daemon.inbox={base / 'inbox'}",
            f"daemon.done_dir={base / 'done'}", f"daemon.failed_dir={base / 'failed'}"]
    if socket_path is not None:
        sets.append(f"daemon.socket_path={socket_path}")
    return [arg for s in sets for arg in ("--set", s)]


# Runs each command (a JSON list of argv lists) as nobody; prints a JSON list of
# [exit status, stderr] (a traceback escaping main() is stderr too).
AS_NOBODY = """
import contextlib, io, json, os, sys, traceback
import daemon.cli, daemon.cli.run, daemon.cli.queue, daemon.job_store, daemon.queueing, daemon.service
daemon.cli.build_parser()
os.setgroups([])
os.setgid({gid})
os.setuid({uid})
assert os.geteuid() == {uid}
results = []
for argv in json.loads(sys.argv[1]):
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = daemon.cli.main(argv)
        except BaseException:
            traceback.print_exc()
            code = -1
    results.append([code, err.getvalue()])
print(json.dumps(results))
"""


def _run_as_nobody(commands: list[list[str]], cwd: Path) -> list[tuple[int, str]]:
    code = AS_NOBODY.format(uid=NOBODY.pw_uid, gid=NOBODY.pw_gid)
    env = dict(os.environ, PYTHONPATH=str(REPO), HOME=str(cwd))
    proc = subprocess.run([sys.executable, "-c", code, json.dumps(commands)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    return [tuple(r) for r in json.loads(proc.stdout)]


def _one_line(stderr: str) -> str:
    assert "Traceback" not in stderr, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith("slicerd: ")
    return lines[0]


COMMANDS = [["status"], ["status", "--json"], ["queue"], ["history"], ["cancel", "3"],
            ["retry", "3"], ["queue", "move", "3", "1"]]


@as_another_user
def test_another_users_work_folder_is_one_line_and_exit_2(shared_base):
    work = shared_base / "work"
    work.mkdir()
    JobStore(work / "slicerd.db").close()       # a job store, as the daemon leaves it
    work.chmod(0o700)                           # as the daemon makes it
    results = _run_as_nobody([[*c, *_settings(shared_base)] for c in COMMANDS], shared_base)
    for command, (code, stderr) in zip(COMMANDS, results):
        line = _one_line(stderr)
        assert code == 2, (command, code, stderr)
        assert str(work) in line and "another user" in line, (command, line)


@as_another_user
def test_a_client_refused_by_uid_is_one_line_and_exit_2(shared_base):
    """The real control server, its socket opened to everyone on purpose: the
    daemon's uid check is what refuses nobody."""
    path = shared_base / "ctl" / "control.sock"
    server = ControlServer(path, lambda request: {"ok": True, "status": {}})
    server.start()
    try:
        path.parent.chmod(0o755)
        path.chmod(0o666)
        commands = [["status"], ["pause"], ["queue"], ["ready"]]
        results = _run_as_nobody([[*c, *_settings(shared_base, path)] for c in commands],
                                 shared_base)
        for command, (code, stderr) in zip(commands, results):
            line = _one_line(stderr)
            assert code == 2, (command, code, stderr)
            assert "closed the connection" in line and "own user" in line, (command, line)
    finally:
        server.close()


@pytest.mark.parametrize("command", [["status"], ["cancel"], ["queue"], ["ready"]])
def test_the_uid_refusal_in_process(tmp_path, monkeypatch, capsys, command):
    """The same refusal for any user running the tests: the server is told the
    client is uid 4242 (``SO_PEERCRED`` would say so for another user)."""
    import daemon.control as control

    monkeypatch.setattr(control, "_peer_uid", lambda conn: 4242)
    path = tmp_path / "work" / "control.sock"
    server = ControlServer(path, lambda request: {"ok": True, "status": {}})
    server.start()
    try:
        code = main([*command, *_settings(tmp_path, path)])
    finally:
        server.close()
    err = capsys.readouterr().err
    line = _one_line(err)
    assert code == 2, err
    assert str(path) in line and "closed the connection" in line


def test_a_server_that_resets_the_connection(tmp_path, capsys):
    """Whatever closes the socket on the client (reset, broken pipe, no
    answer): one line, exit 2."""
    path = tmp_path / "s.sock"
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(path))
    listener.listen(4)
    import threading

    def close_each():
        for _ in range(2):
            conn, _ = listener.accept()
            conn.close()

    thread = threading.Thread(target=close_each, daemon=True)
    thread.start()
    try:
        for command in (["status"], ["resume", "2"]):
            code = main([*command, *_settings(tmp_path, path)])
            line = _one_line(capsys.readouterr().err)
            assert code == 2 and "closed the connection" in line
    finally:
        thread.join(5)
        listener.close()


def test_no_daemon_is_still_exit_1_with_the_store(tmp_path, capsys):
    """Nothing answers and the job store is ours: the offline status, exit 1."""
    (tmp_path / "work").mkdir()
    JobStore(tmp_path / "work" / "slicerd.db").close()
    code = main(["status", *_settings(tmp_path)])
    out, err = capsys.readouterr()
    assert code == 1 and "no slicerd is running" in err and "not running; job store" in out
