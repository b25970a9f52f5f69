"""The embedded MLflow server (orchestration.embedded_tracking.MlflowServer) ends with the process that started
it, however that ends: here killed, from a process with many threads as a sweep driver has (Ray's,
gRPC's, MLflow's). (Stopped by its starter, the sweep tests check that it leaves nothing behind.) A
parent-death signal, which the server once relied on, arrives once per exiting thread, and `mlflow
server` deadlocked on the second one in most such kills (docs/tracking.md has the count), so two kills
would almost always have found it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from orchestration.embedded_tracking import server_answers

pytestmark = pytest.mark.slow

STARTER = """
import os, sys, threading, time
from pathlib import Path
from orchestration.embedded_tracking import MlflowServer
for _ in range(300):
    threading.Thread(target=time.sleep, args=(600,), daemon=True).start()
server = MlflowServer(Path(sys.argv[1]))
server.start()
server.wait_until_ready()
print(server.url, os.getpgid(server.process.pid), os.getsid(server.process.pid) != os.getsid(0), flush=True)
time.sleep(600)
"""


def live_members(group: int) -> list[int]:
    """The processes of a process group that have not exited (zombies waiting for a reaper excluded)."""
    members = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:  # the process ended while listed
            continue
        if int(fields[2]) == group and fields[0] != "Z":
            members.append(int(stat.parent.name))
    return members


def test_a_killed_multithreaded_starter_leaves_no_server_behind(tmp_path):
    for attempt in (1, 2):  # one directory: the second start finds the database made
        starter = subprocess.Popen([sys.executable, "-c", STARTER, str(tmp_path)], stdout=subprocess.PIPE, text=True)
        try:
            url, group, own_session = starter.stdout.readline().split()
            assert server_answers(url)
            assert own_session == "True"  # a Ctrl-C to the sweep reaches only the driver
        finally:
            starter.send_signal(signal.SIGKILL)
            starter.wait()
        # The server's process group: `mlflow server` and the uvicorn process it starts.
        deadline = time.monotonic() + 60
        while (left := live_members(int(group))) and time.monotonic() < deadline:
            time.sleep(0.2)
        if left:  # not to leave them to the rest of the suite
            os.killpg(int(group), signal.SIGKILL)
        assert left == [], f"kill {attempt}: the server's processes {left} outlived their killed starter"
        assert not server_answers(url)
