"""The errors a user can cause and fix (a bad option, file, checkpoint or run folder), and
how the command lines report them: one line naming the argument or file and what was
expected, exit status 1, no traceback (--debug, or GAVE_DEBUG=1, shows it)."""

import functools
import os
import sys


class UserError(Exception):
    """An expected error of the user's input; its message names the argument or file."""


ENV_DEBUG = "GAVE_DEBUG"  # "1": tracebacks of expected errors too; "0" or unset: one line


def first_line(e):
    """An exception's first message line, for a one-line error (its type where it has none)."""
    lines = str(e).splitlines()
    return lines[0][:300] if lines else type(e).__name__


def user_message(e):
    """An expected error's message; for one that a DataLoader worker raised, the worker's
    own message (torch re-raises it with "Caught X in DataLoader worker process N" and the
    worker's traceback as its message, whose last line is the original one)."""
    text = str(e)
    if text.startswith("Caught ") and "Original Traceback" in text:
        last = text.rstrip().splitlines()[-1]
        return last.split(": ", 1)[1] if ": " in last else last
    return text


def debug_wanted(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    return "--debug" in argv or os.environ.get(ENV_DEBUG) == "1"


def add_debug_flag(parser):
    parser.add_argument("--debug", action="store_true", help="show the Python traceback of an error")
    return parser


def environment_problem():
    """What is wrong with the environment variables the command lines read (GAVE_DEBUG,
    bilateral_slice's BILATERAL_SLICE_BACKEND), or None: checked at the start, not in the
    first forward pass after the data is built."""
    if os.environ.get(ENV_DEBUG, "") not in ("", "0", "1"):
        return f"{ENV_DEBUG}={os.environ[ENV_DEBUG]!r}: expected 1 (show tracebacks) or 0, or unset"
    from bilateral_slice._backends import BACKENDS, ENV_BACKEND, unavailable_reason

    forced = os.environ.get(ENV_BACKEND, "")
    if forced not in ("", "auto") + BACKENDS:
        return f"{ENV_BACKEND}={forced!r}: expected one of {', '.join(('auto',) + BACKENDS)}, or unset"
    reason = unavailable_reason(forced, "cpu") if forced in ("native", "warp") else None  # not the device's fault
    if reason:
        return f"{ENV_BACKEND}={forced!r}: that backend cannot run here: {reason}"
    return None


def reported(prog):
    """Decorates a command line's main(argv=None): a bad environment variable is one line
    and exit status 2 (before any work); a UserError (or a missing file) one line on
    stderr and exit status 1."""
    def wrap(main):
        @functools.wraps(main)
        def run(argv=None):
            problem = environment_problem()
            if problem:
                print(f"{prog}: error: {problem}", file=sys.stderr)
                sys.exit(2)
            try:
                return main(argv)
            except (UserError, FileNotFoundError, FileExistsError) as e:
                if debug_wanted(argv):
                    raise
                print(f"{prog}: error: {user_message(e)}", file=sys.stderr)
                sys.exit(1)
        return run
    return wrap
