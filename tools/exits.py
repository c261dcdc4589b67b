"""Exit codes, and the one place that maps the project's errors to them (`guarded`).

0 success; 1 a difference found (`replay --verify`, `diff`); 2 bad input (`UserError`, a
missing or unreadable file, a refused connection: one line on stderr); 3 a degraded run;
4 an agent lost its world (`v2x_mass.agent.WorldLost`); 5 `simulate` broke the promise it
offered; 130 Ctrl-C; 143 SIGTERM (handled as Ctrl-C is: children reaped, temporary keys
removed). Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import asyncio
import signal
import sys

from v2x_mass.errors import UserError

EXIT_DIFFERENT = 1
EXIT_BAD_INPUT = 2
EXIT_DEGRADED = 3       # the run finished, but degraded (see `tools.cli.degradations`)
EXIT_LOST = 4           # an agent lost its run: the world or the router went away
EXIT_PROMISE_BROKEN = 5  # the promise was offered and broken (a collision, a headway < 0.5 s
                         # or a barrier violation no shield reported)
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143
# bad input that is not ours to subclass: files and connections
OS_USER_ERRORS = (FileNotFoundError, FileExistsError, PermissionError, IsADirectoryError,
                  NotADirectoryError)


class CliError(UserError):
    """A user-facing error of the command line: printed as one line, exit code 2."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, handled as Ctrl-C is: children reaped, temporary keys removed."""


def _on_sigterm(signum, frame):
    raise Terminated()


def run_async(coro):
    """`asyncio.run(coro)`, with the coroutine closed on the way out: a Ctrl-C or SIGTERM that
    lands before the loop has started it leaves no "coroutine ... was never awaited" warning
    beside the one line `guarded` prints."""
    try:
        return asyncio.run(coro)
    finally:
        coro.close()


def guarded(main, announce_signals: bool = True) -> int:
    """Run `main()` (returning an exit code) with SIGTERM turned into `Terminated`, and every
    project error turned into its one line and exit code. `announce_signals=False`: an
    interruption exits with its code silently (a run's own agent processes: the run that
    stopped them says it, once)."""
    if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return main()
    except KeyboardInterrupt as e:
        term = isinstance(e, Terminated)
        if announce_signals:
            print(f"v2x-mass: {'terminated' if term else 'interrupted'}", file=sys.stderr)
        return EXIT_TERMINATED if term else EXIT_INTERRUPTED
    except ConnectionError as e:
        from v2x_mass.agent import WorldLost
        if not isinstance(e, WorldLost):
            print(f"v2x-mass: error: {e}", file=sys.stderr)
            return EXIT_BAD_INPUT
        print(f"v2x-mass: {e}", file=sys.stderr)
        return EXIT_LOST
    except (UserError, *OS_USER_ERRORS) as e:
        print(f"v2x-mass: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
