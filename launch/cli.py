"""``signalfree``: the one command-line entry point, a thin dispatcher over command modules.

Each subcommand lives in its own module of ``signalfree.launch`` (the table :data:`COMMANDS`)
that exposes two functions and imports only light things at its top (never cvxpy or zenoh;
import those inside ``command``)::

    def add_arguments(parser: argparse.ArgumentParser) -> None: ...
    def command(args: argparse.Namespace) -> int: ...    # an exit code, see below

Only the module of the subcommand being run is imported, so ``signalfree --help`` and
``signalfree --version`` stay fast, and a module that is not there yet does not break the
others: its subcommand prints ``... not available in this build`` and exits 3. Dropping the
module into ``launch/`` is all it takes to enable it.

Exit codes, for every command:

- 0 success;
- 1 a check found a problem (an unsafe run, a failed audit);
- 2 unusable input or arguments: argparse errors, and a
  :class:`~signalfree.common.errors.ConfigError`, ``LogError`` or ``MessageError``;
- 3 any other failure: another ``SignalfreeError``, an unexpected exception (one line
  ``InternalError: ...``; the traceback only with ``--log-level debug``), a missing module;
- 130 interrupted (Ctrl-C).

Use::

    signalfree --version
    signalfree solo --type shev --v0 5 --json
    main(["solo", "--type", "cv", "--v0", "8"])      # in-process; returns the exit code
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
import traceback
from dataclasses import dataclass
from typing import Callable, Sequence

from signalfree.common.errors import ConfigError, LogError, MessageError, SignalfreeError

EXIT_OK = 0
EXIT_PROBLEM = 1
EXIT_USAGE = 2
EXIT_FAILURE = 3
EXIT_INTERRUPTED = 130

LOG_LEVELS = ("debug", "info", "warning", "error")
PACKAGE = "signalfree.launch"
NOT_AVAILABLE = "not available in this build"


@dataclass(frozen=True)
class CommandSpec:
    """Where a subcommand lives (a module name inside ``signalfree.launch``) and its help."""

    module: str
    help: str


# Order is the order of ``signalfree --help``.
COMMANDS: dict[str, CommandSpec] = {
    "solo": CommandSpec("solo", "one CAV alone through the control and merging zones"),
    "run": CommandSpec("run", "the paper's scenario (20 CAVs): router, recorder, "
                              "coordinator and one process per CAV, recorded to MCAP"),
    "router": CommandSpec("cmd_router", "the Zenoh router every process of a run connects to"),
    "coordinator": CommandSpec("cmd_coordinator", "the coordinator process (relays plans)"),
    "recorder": CommandSpec("cmd_recorder", "the recorder process (every message to MCAP)"),
    "agent": CommandSpec("cmd_agent", "one CAV's agent process (local MPC)"),
    "credentials": CommandSpec("cmd_credentials", "a secure run's passwords and certificates "
                                                  "for nodes started by hand"),
    "info": CommandSpec("log_info", "summary of an MCAP log: run, topics, counts, truncation"),
    "replay": CommandSpec("log_replay", "replay a log's messages in order"),
    "audit": CommandSpec("log_audit", "safety verdict and checks on a recorded run"),
    "export": CommandSpec("log_export", "export a log's trajectories and plans as tables"),
    "plot": CommandSpec("log_plot", "plot a recorded run (speeds, times, energy)"),
    "foxglove": CommandSpec("log_foxglove", "serve or convert a log for Foxglove"),
    "recover": CommandSpec("log_recover", "rewrite the complete part of a truncated log"),
    "study": CommandSpec("study", "the paper's parameter studies over many runs"),
    "compare": CommandSpec("compare", "crossing-order policies, the conflict-free floor and "
                                      "SUMO's signals on the same arrivals: one table"),
    "optimum": CommandSpec("optimum", "the centralised optimum of a log's arrivals and order "
                                      "against the DMPC's cost"),
    "baseline": CommandSpec("baseline", "SUMO's actuated and static signals and the "
                                        "conflict-free floor on a log's own arrivals"),
}

Handler = Callable[[argparse.Namespace], int]


class _Unavailable:
    """The handler of a subcommand whose module is missing or does not plug in."""

    def __init__(self, name: str, reason: str) -> None:
        self.name, self.reason = name, reason

    def __call__(self, _args: argparse.Namespace) -> int:
        print(f"signalfree {self.name}: {NOT_AVAILABLE} ({self.reason})", file=sys.stderr)
        return EXIT_FAILURE


def _load(name: str, spec: CommandSpec) -> tuple[Callable[[argparse.ArgumentParser], None] | None,
                                                  Handler]:
    """Import the module of ``name``: (add_arguments, command), or (None, an _Unavailable).

    Only the module's own absence counts as "not available"; a module that is there but fails
    to import (a bug, a missing dependency) raises, and main() reports it as a failure.
    """
    full = f"{PACKAGE}.{spec.module}"
    try:
        module = importlib.import_module(full)
    except ModuleNotFoundError as exc:
        if exc.name != full:
            raise
        return None, _Unavailable(name, f"no module {full}")
    add = getattr(module, "add_arguments", None)
    run = getattr(module, "command", None)
    if not callable(add) or not callable(run):
        missing = [n for n, f in (("add_arguments", add), ("command", run)) if not callable(f)]
        return None, _Unavailable(name, f"{full} has no {' or '.join(missing)}()")
    return add, run


def _selected(argv: Sequence[str]) -> str | None:
    """The subcommand named in ``argv``: its first token that is not a global option."""
    skip = False
    for token in argv:
        if skip:
            skip = False
            continue
        if token == "--":
            return None
        if token == "--log-level":
            skip = True
            continue
        if token.startswith("-"):
            continue
        return token if token in COMMANDS else None
    return None


def build_parser(selected: str | None = None) -> tuple[argparse.ArgumentParser, Handler | None]:
    """The parser, with the arguments of the ``selected`` subcommand only (its module is
    imported; the others are listed by name and help). Also returns that subcommand's handler.
    """
    from signalfree.common.version import __version__

    parser = argparse.ArgumentParser(
        prog="signalfree",
        description="Connected automated vehicles at a signal-free intersection under "
                    "decentralized convex MPC (Tang et al., IFAC 2023).",
        epilog="exit codes: 0 ok, 1 a check found a problem, 2 unusable input, 3 other failure",
        allow_abbrev=False,  # _selected() reads the global options literally
    )
    parser.add_argument("--version", action="version", version=f"signalfree {__version__}")
    parser.add_argument("--log-level", choices=LOG_LEVELS, default="warning",
                        help="logging threshold on stderr (default: warning); "
                             "debug also prints tracebacks")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    handler: Handler | None = None
    for name, spec in COMMANDS.items():
        sp = sub.add_parser(name, help=spec.help, description=spec.help)
        if name != selected:
            continue
        add, handler = _load(name, spec)
        if add is not None:
            add(sp)
        else:
            sp.description = f"{spec.help} ({NOT_AVAILABLE})"
    return parser, handler


def _configure_logging(level_name: str) -> None:
    level = getattr(logging, level_name.upper())
    root = logging.getLogger()
    if not root.handlers:
        logging.basicConfig(level=level, stream=sys.stderr,
                            format="%(levelname)s %(name)s: %(message)s")
    root.setLevel(level)


def _one_line(text: str) -> str:
    return " ".join(text.split())


def _exit_code(exc: SystemExit) -> int:
    code = exc.code
    if code is None:
        return EXIT_OK
    if isinstance(code, int):
        return code
    print(code, file=sys.stderr)  # sys.exit("message") convention
    return EXIT_FAILURE


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``), run the subcommand, return its exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = False
    try:
        parser, handler = build_parser(_selected(argv))
        args, extra = parser.parse_known_args(argv)
        debug = args.log_level == "debug"
        _configure_logging(args.log_level)
        if isinstance(handler, _Unavailable):
            return handler(args)  # its arguments are unknown: accept whatever came
        if extra:
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
        if handler is None:  # _selected() and argparse disagree: should not happen
            parser.error(f"cannot dispatch {args.command!r}")
        return int(handler(args))
    except SystemExit as exc:  # argparse (exit 2, or 0 for --help/--version), sys.exit()
        return _exit_code(exc)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except SignalfreeError as exc:
        if debug:
            traceback.print_exc()
        print(f"{type(exc).__name__}: {_one_line(str(exc))}", file=sys.stderr)
        return EXIT_USAGE if isinstance(exc, (ConfigError, LogError, MessageError)) \
            else EXIT_FAILURE
    except BrokenPipeError:
        # `signalfree ... | head`: the reader left. Point stdout at devnull so the interpreter's
        # final flush does not raise again.
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return EXIT_OK
    except Exception as exc:  # noqa: BLE001 - the last line of defence of the CLI
        if debug:
            traceback.print_exc()
        print(f"InternalError: {type(exc).__name__}: {_one_line(str(exc))}", file=sys.stderr)
        return EXIT_FAILURE


if __name__ == "__main__":
    sys.exit(main())
