"""One way for every console command to fail: a one-line error, never a traceback.

`run_cli(app, prog)` runs a Typer app the way its console script does and turns what a user can
get wrong (a bad option value, a config that does not validate, a missing or wrong-kind file, a
recording that is not a bag, an endpoint nobody answers on) into

    explorer: error: <what is wrong>; <what to do>

on stderr with exit code 2. Anything else (a bug) is one line too, with exit code 1. The
traceback is still there for whoever needs it: `--debug` anywhere on the command line, or
`PERSEPHONE_DEBUG=1` in the environment.

And one way for every process of a mission to start under its security profile
(`enforce_profile`: a partial setup refused as one line, a lab run announced by a banner).

And one way for a long-running command (a node, `inspector listen`) to be stopped:
`stop_on_signals`. Here rather than with the nodes, so the Inspector needs no Explorer node code.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from typing import Any

import typer

DEBUG_ENV = "PERSEPHONE_DEBUG"
USAGE_EXIT = 2
BUG_EXIT = 1


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM (the main thread's handlers)."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def profile_override(secure: bool | None) -> list[str]:
    """`--secure` / `--insecure` (True / False) as the `security.profile` config override; none
    without either."""
    return [] if secure is None else [f"security.profile={'secure' if secure else 'lab'}"]


def enforce_profile(pieces: Any, profile: str | None, prog: str) -> None:
    """Hold a process's security `pieces` (explorer.security_profile.Pieces) to `profile`: a
    partial setup raises SecurityProfileError (a ValueError: `run_cli` prints it as one line,
    exit 2); a lab run prints its WARNING banner on stderr."""
    from explorer.security_profile import check

    banner = check(pieces, profile).banner(prog)  # type: ignore[arg-type]
    if banner is not None:
        print(banner, file=sys.stderr, flush=True)


def one_line(exc: BaseException) -> str:
    """A message of one line: pydantic's multi-line ValidationError as `field: problem; ...`."""
    errors = getattr(exc, "errors", None)
    if callable(errors) and type(exc).__name__ == "ValidationError":
        try:
            parts = [f"{'.'.join(str(p) for p in e.get('loc', ())) or 'value'}: {e.get('msg', '')}" for e in errors()]
        except Exception:  # noqa: BLE001 - fall back to the plain text below
            parts = []
        if parts:
            return f"invalid {getattr(exc, 'title', 'value')}: " + "; ".join(parts)
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text


def _is_input_error(exc: BaseException) -> bool:
    """What the user can fix: values, files, recordings, endpoints (not our bugs)."""
    if isinstance(exc, ValueError | OSError | KeyError | LookupError | TimeoutError):
        return True
    # rosbags' reader errors (a .pcd given as a bag, a torn bag) do not derive from ValueError.
    return type(exc).__module__.startswith("rosbags") or type(exc).__name__ in {
        "AnyReaderError",
        "ReaderError",
        "ZError",
    }


def _hint(exc: BaseException, prog: str) -> str:
    """What to do, where the message does not say it already (an error class may carry `hint`)."""
    if isinstance(getattr(exc, "hint", None), str):
        return exc.hint  # type: ignore[attr-defined]
    name = type(exc).__name__
    if isinstance(exc, FileNotFoundError):
        return "check the path"
    if name in {"AnyReaderError", "ReaderError"} or type(exc).__module__.startswith("rosbags"):
        return "give a rosbag2 folder (metadata.yaml + .mcap or .db3) or a simulator output folder holding bag/"
    if name == "ZError":
        return "check the endpoint and that the Explorer's router is up"
    return f"see `{prog} --help` of this command, or rerun with --debug for the traceback"


def run_cli(app: Any, prog: str, argv: list[str] | None = None) -> None:
    """Run `app` (a Typer app) on argv (default sys.argv[1:]) and exit with its code."""
    args = list(sys.argv[1:] if argv is None else argv)
    debug = os.environ.get(DEBUG_ENV, "") not in ("", "0")
    if "--debug" in args:
        args.remove("--debug")
        debug = True
    try:
        result = app(args=args, prog_name=prog, standalone_mode=False)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except typer.Abort:
        print(f"{prog}: aborted", file=sys.stderr)
        sys.exit(130)
    except typer.TyperException as exc:  # click's usage errors (Typer vendors click)
        if type(exc).__name__ == "NoArgsIsHelpError":  # `explorer` alone, or a group alone: its help
            print(exc.ctx.get_help() if getattr(exc, "ctx", None) is not None else exc.format_message())
            sys.exit(0)
        context = getattr(exc, "ctx", None)
        command = context.command_path if context is not None else prog
        print(f"{prog}: error: {one_line(RuntimeError(exc.format_message()))}; see `{command} --help`", file=sys.stderr)
        sys.exit(getattr(exc, "exit_code", USAGE_EXIT) or USAGE_EXIT)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        sys.exit(130)
    except Exception as exc:  # noqa: BLE001 - the one place every command's failure is reported
        if debug:
            raise
        code = USAGE_EXIT if _is_input_error(exc) else BUG_EXIT
        kind = "error" if code == USAGE_EXIT else f"internal error ({type(exc).__name__})"
        hint = _hint(exc, prog)
        print(f"{prog}: {kind}: {one_line(exc)}" + (f"; {hint}" if hint else ""), file=sys.stderr)
        sys.exit(code)
    sys.exit(result if isinstance(result, int) else 0)
