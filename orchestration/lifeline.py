"""`python -m orchestration.lifeline COMMAND...`: runs COMMAND for as long as the process that started
this one lives (the driver's embedded MLflow server).

The starter gives this process a pipe as its stdin and never writes to it. When the starter ends,
however it ends (SIGKILL included), the pipe reads end-of-file; the starter stops COMMAND the same way,
by closing the pipe. COMMAND's process group (this process leads it, and holds COMMAND and whatever
COMMAND starts) then gets one SIGTERM, and SIGKILL if it is still there `STOP_TIMEOUT_S` later.

Why not a parent-death signal (prctl PR_SET_PDEATHSIG) in COMMAND itself: the kernel sends it again
each time one of a multithreaded parent's threads exits, so a killed driver sends a burst of SIGTERMs.
`mlflow server` (MLflow 3.18) forwards SIGTERM to its uvicorn process from a handler that takes a lock
(the `threading.Event` of `_forward_signal`, added by mlflow/mlflow#20373; no upstream issue reports the
deadlock), and a second signal inside the first handler deadlocks it, leaving the server running
(docs/tracking.md has how often).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

STOP_TIMEOUT_S = 30.0


def stop_the_group_when_stdin_closes() -> None:
    sys.stdin.buffer.read()
    os.killpg(0, signal.SIGTERM)
    time.sleep(STOP_TIMEOUT_S)
    os.killpg(0, signal.SIGKILL)


def main(command: list[str]) -> int:
    # The group's SIGTERM is for COMMAND's processes: this one stays, to send SIGKILL if they linger. (A
    # handler, not SIG_IGN, which COMMAND would inherit.)
    signal.signal(signal.SIGTERM, lambda signum, frame: None)
    server = subprocess.Popen(command, stdin=subprocess.DEVNULL)
    threading.Thread(target=stop_the_group_when_stdin_closes, daemon=True).start()
    return server.wait()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
