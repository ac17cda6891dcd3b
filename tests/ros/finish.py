"""Ends a harness script with its exit status even when the middleware's shutdown hangs.

Fast DDS now and then blocks in `destroy_node`, `rclpy.shutdown` or the interpreter's own
finalisation after the script's work is done; a test waiting on the script would then wait
forever. The work is flushed first, a timer exits with the same status if the shutdown takes
longer than `within` seconds, and the process ends with `os._exit` so that no finaliser runs
after the clean shutdown either (that is where participant teardown hangs most). The timer is
a Python thread, which cannot run while a hang holds the interpreter lock; faulthandler's
watchdog, a C thread, ends the process 5 s later in that case, with status 1 and the stack
of the hang on stderr.
"""

import faulthandler
import os
import sys
import threading

import rclpy


def finish(node, code=0, within=10.0):
    """Destroys `node`, shuts rclpy down and exits the process with `code`; never returns."""
    sys.stdout.flush()
    sys.stderr.flush()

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
