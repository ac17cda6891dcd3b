"""Ends a harness script with its own exit status even when the middleware's shutdown hangs.

Fast DDS now and then blocks in `destroy_node`, `rclpy.shutdown` or the interpreter's own
finalisation after the script's work is done, sometimes holding the interpreter lock, where no
Python thread can run and only faulthandler's C watchdog can end the process, with status 1.
A test must neither wait forever on such a script nor read that 1 as the script's verdict.

So every harness script runs under `supervise()`: the process the test started runs the script
again as a child and never loads the middleware itself. `finish()` in the child reports its
status through a pipe before it tears the middleware down; the supervisor gives the teardown
`within` seconds, kills the child if it is still running then, and exits with the reported
status. A child that ends without reporting (an exception, a bad argument) passes its own exit
status through. The child dies with its supervisor, so killing the script kills both.
"""

import ctypes
import faulthandler
import os
import signal
import subprocess
import sys
import threading

_STATUS_FD = "OWAS_HARNESS_STATUS_FD"
_SUPERVISOR = "OWAS_HARNESS_SUPERVISOR"
# Seconds the supervisor gives a reported child for its middleware teardown.
_TEARDOWN = 10.0


def supervise():
    """Runs this script as a supervised child; returns only in the child."""
    if _STATUS_FD in os.environ:
        _die_with_supervisor()
        return
    read_end, write_end = os.pipe()
    env = dict(os.environ)
    env[_STATUS_FD] = str(write_end)
    env[_SUPERVISOR] = str(os.getpid())
    child = subprocess.Popen([sys.executable] + sys.argv, env=env, pass_fds=(write_end,))
    os.close(write_end)
    with os.fdopen(read_end, "rb") as status:
        # Returns at the child's report, or empty at its exit (the write end closes).
        line = status.readline()
    if not line.strip():
        code = child.wait()
        os._exit(code if code >= 0 else 128 - code)
    code = int(line)
    try:
        child.wait(timeout=_TEARDOWN)
    except subprocess.TimeoutExpired:
        print(f"{os.path.basename(sys.argv[0])}: middleware shutdown still running after"
              f" {_TEARDOWN:.0f} s; killed it, exiting with the reported status {code}",
              file=sys.stderr, flush=True)
        child.kill()
        child.wait()
    os._exit(code)


def _die_with_supervisor():
    """Asks the kernel to kill this process when its supervisor dies (Linux prctl)."""
    pr_set_pdeathsig = 1
    try:
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        return
    # The supervisor may have died before the request took effect.
    if str(os.getppid()) != os.environ.get(_SUPERVISOR):
        os._exit(1)


def _report(code):
    fd = os.environ.get(_STATUS_FD)
    if fd is None:
        return
    try:
        os.write(int(fd), f"{code}\n".encode())
        os.close(int(fd))
    except OSError:
        pass


def finish(node, code=0, within=_TEARDOWN):
    """Reports `code`, destroys `node`, shuts rclpy down and exits with `code`; never returns."""
    import rclpy

    sys.stdout.flush()
    sys.stderr.flush()
    _report(code)

    # Unsupervised runs (a script started by hand) still end: a Python timer if the hang
    # leaves the interpreter lock free, faulthandler's C watchdog (status 1) if it does not.
    def give_up():
        print(f"{os.path.basename(sys.argv[0])}: middleware shutdown still running after {within:.0f} s;"
              f" exiting with status {code}", file=sys.stderr, flush=True)
        os._exit(code)

    timer = threading.Timer(within, give_up)
    timer.daemon = True
    timer.start()
    faulthandler.dump_traceback_later(within + 5.0, exit=True)
    node.destroy_node()
    rclpy.try_shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
