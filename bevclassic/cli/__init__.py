"""The ``bevclassic`` command line: one module per subcommand, imported on use.

Each subcommand module defines ``add_arguments(parser)`` and ``run(args) -> int``.
The library never prints; this package does, to stdout for results and stderr
for errors and progress. Exit codes: 0 ok, 1 failed (bad data, failed checks, a file
that cannot be written), 2 usage error, 130 interrupted, 143 terminated (SIGTERM).
Whatever the command: no traceback for a closed output pipe (``| head``), a SIGTERM
stops the command like Ctrl-C does (its ``finally`` blocks run, pool workers stop). With
``--json`` every exit that is not the command's own result (a usage error, Ctrl-C, SIGTERM, a
failure, a defect's traceback) prints one ``{"error": ..., "exit_code": ...}`` object on stdout.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import signal
import sys

from .. import __version__
from ..errors import BevError

# name -> (module, one-line help). Modules that are not present are not listed.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("bevclassic.cli.demo", "run the whole pipeline on an embedded synthetic town (no download)"),
    "synth": ("bevclassic.cli.synth", "write a synthetic-town dataset (format v1)"),
    "validate": ("bevclassic.cli.validate", "check a dataset against format v1 and summarise it"),
    "eval": ("bevclassic.cli.eval", "localize every sample of a dataset and score it"),
    "eval-compare": ("bevclassic.cli.eval_compare", "one table comparing several eval runs"),
    "localize": ("bevclassic.cli.localize", "field-debugging bundle for one sample"),
    "presets": ("bevclassic.cli.presets", "list the localizer presets"),
    "plugins": ("bevclassic.cli.plugins", "list segmenters, retrievers and aligners with their options"),
    "map": ("bevclassic.cli.map", "summarise or render vector maps (nuScenes, GeoJSON, AV2, Lanelet2, "
                                     "OpenStreetMap) to base maps"),
    "dataset": ("bevclassic.cli.dataset", "build datasets from nuScenes, Argoverse 2 or a vector map"),
    "bev": ("bevclassic.cli.bev", "build a BEV raster from a sample's sensors or a point cloud"),
    "train-retriever": ("bevclassic.cli.train_retriever", "train the learned cross-attention retriever"),
    "index": ("bevclassic.cli.index",
              "build the retrieval index of a map (or of every map of a dataset) ahead of time"),
}


def positive_int(text: str) -> int:
    """argparse type: a whole number >= 1 (counts of samples, frames)."""
    return whole_number(text, "a positive integer", lo=1)


def non_negative_int(text: str) -> int:
    """argparse type: a whole number >= 0 (seeds, history lengths)."""
    return whole_number(text, "a non-negative integer", lo=0)


def whole_number(text: str, what: str, *, lo: int, hi: int | None = None) -> int:
    """argparse type body: ``text`` as a whole number in [lo, hi], else "expected WHAT, got TEXT"."""
    try:
        v = int(text)
    except ValueError:
        v = None
    if v is None or v < lo or (hi is not None and v > hi):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return v


def path(text: str) -> str:
    """argparse type of every argument that names a file or folder (a preset too, which may be one): a path given
    as an empty (or blank) string is a usage error. "" is the working folder to ``Path``: ``eval --out ""`` wrote
    a run there, ``--preset ""`` ran the default, ``index --out ""`` and ``presets --write ""`` were taken as not
    given."""
    from .._io import is_empty_path

    if is_empty_path(text):
        raise argparse.ArgumentTypeError(_empty_path_text())
    return text


def _empty_path_text() -> str:
    """What :func:`path` says, after argparse's "argument NAME: " (the library's message for an empty path)."""
    from .._io import empty_path_message

    return empty_path_message("").removeprefix(": ")


def add_allow_outside(p) -> None:
    """``--allow-outside-paths``: the flag the dataset reader's refusal of such a path names, on
    every command that opens a dataset."""
    p.add_argument("--allow-outside-paths", action="store_true",
                   help="accept sample paths that are absolute or lead outside the dataset folder")


def add_verbosity(p, *, quiet: str = "no progress bar, only the results",
                  verbose: str = "more detail as it goes (stderr)") -> None:
    """``--quiet`` / ``--verbose`` (exclusive), the same on every long command."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("-q", "--quiet", action="store_true", help=quiet)
    g.add_argument("-v", "--verbose", action="store_true", help=verbose)


def _available() -> dict[str, tuple[str, str]]:
    return {k: v for k, v in SUBCOMMANDS.items() if importlib.util.find_spec(v[0]) is not None}


class UsageExit(SystemExit):
    """An argparse usage error (exit 2, as argparse exits), carrying its message for ``--json``."""

    def __init__(self, message: str):
        super().__init__(2)
        self.message = message


class EmptyPathExit(UsageExit):
    """A path argument given as "" (:func:`path`): said by :func:`main` as the command's failure, exit 2, with
    ``--json`` in the command's own shape (a script's unset variable, not a mistyped command line)."""

    def __init__(self, command: str, message: str):
        super().__init__(message)
        self.command = command


class _Parser(argparse.ArgumentParser):
    """argparse's parser, whose usage error keeps its message (for the ``--json`` object); what it
    prints and its exit code are argparse's own."""

    def error(self, message):
        words = self.prog.split()
        if message.endswith(f": {_empty_path_text()}") and len(words) > 1:  # a command's path (path())
            raise EmptyPathExit(words[1], message)
        self.print_usage(sys.stderr)
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise UsageExit(message)


class _JsonProbe(argparse.ArgumentParser):
    def error(self, message):
        raise ValueError(message)


def _asks_json(argv: list[str]) -> bool:
    """Whether ``argv`` gives ``--json`` (or a prefix of it, as argparse reads one) before its arguments
    could be parsed: a usage error's JSON object then goes to stdout too."""
    probe = _JsonProbe(add_help=False)
    probe.add_argument("--json", action="store_true")
    try:
        return probe.parse_known_args(argv)[0].json
    except ValueError:  # --json=1 and the like: argparse refuses them as the command's parser will
        return any(a.startswith("--json") for a in argv)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="bevclassic",
        description="Classical BEV map matching: re-localize a vehicle on a known map without GNSS.")
    p.add_argument("--version", action="version", version=f"bevclassic {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, (mod, helptext) in _available().items():
        sp = sub.add_parser(name, help=helptext, description=helptext)
        sp.set_defaults(_module=mod)
        # argument definitions live in the module; import it only to build this parser
        importlib.import_module(mod).add_arguments(sp)
    return p


class Terminated(BaseException):
    """SIGTERM arrived (``timeout``, a batch scheduler): unwinds like KeyboardInterrupt."""


def _on_sigterm(signum, frame):
    raise Terminated()


def _silence_stdout() -> None:
    """After a broken pipe, point stdout at /dev/null so that the interpreter's final flush
    does not print a second error."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):
        pass


def _with_flag_hint(e: BevError, args) -> str:
    """The error's text; a raster-limit refusal also names ``--max-raster-mb`` on the commands
    that have it (the library's message names only the environment variable, which works for all)."""
    msg = str(e)
    if "max_raster_mb" not in vars(args):
        return msg
    from ..raster import RAISE_LIMIT_HINT

    return msg.replace(RAISE_LIMIT_HINT, f"{RAISE_LIMIT_HINT} or --max-raster-mb MiB")


#: whether the running command printed its own ``--json`` result (:func:`print_json`): an exit after it then
#: prints no error object (set and read by :func:`main`'s one call)
_result_printed = False


def print_json(obj, **dumps) -> None:
    """Print a command's ``--json`` result: one object on stdout, flushed, with SIGINT and SIGTERM held until it
    is out and recorded. A Ctrl-C landing after a command printed its object, before :func:`main` returned,
    added the ``{"error": "interrupted"}`` object: stdout held two (tidy19)."""
    global _result_printed
    import json

    text = json.dumps(obj, **dumps)
    pending: list[int] = []
    # Python's handlers, not the thread's signal mask: another thread (tqdm's monitor, torch's) takes a signal
    # the main thread blocks, and its Python handler then runs in the main thread all the same
    try:
        before = {s: signal.signal(s, lambda signum, frame: pending.append(signum))
                  for s in (signal.SIGINT, signal.SIGTERM)}
    except ValueError:  # not the main thread (an embedding application): signals are left alone
        before = {}
    try:
        print(text, flush=True)
        _result_printed = True
    finally:
        for s, handler in before.items():
            signal.signal(s, handler)
        if pending:  # handled now, as it would have been: the object is out
            handler = before.get(pending[0])
            if callable(handler):
                handler(pending[0], None)
            elif handler == signal.SIG_DFL:
                signal.raise_signal(pending[0])


def failed(args, message: str, code: int, *, command: str | None = None) -> int:
    """Say a command's failure on stderr and, for ``--json``, as the one JSON object on stdout
    (``{"error": ..., "exit_code": ...}``: a script reading stdout gets an object either way). ``command``:
    the name the message starts with; default the command with its subcommand ("dataset from-map", "map info":
    a builder's or reader's error said "bevclassic dataset: error:" where the command's own said "dataset
    nuscenes")."""
    if command is None:
        sub = getattr(args, f"{args.command}_command", None)
        command = f"{args.command} {sub}" if isinstance(sub, str) else args.command
    print(f"bevclassic {command}: error: {message}", file=sys.stderr)
    if getattr(args, "json", False) and args.command == "validate":  # its report's own shape: one object either way
        print_json({"valid": False, "errors": [message], "warnings": [], "exit_code": code}, indent=2)
    elif getattr(args, "json", False):
        _json_error(message, code)
    return code


def _json_error(message: str, code: int) -> None:
    """The ``--json`` object of an exit that is not the command's own result, after whatever the
    command already wrote to stdout (flushed first: nothing written is lost or reordered); none after the
    command's own object (:func:`print_json`), which stdout already holds."""
    import json

    if _result_printed:
        return

    try:
        sys.stdout.flush()
        print(json.dumps({"error": message, "exit_code": code}), flush=True)
    except (BrokenPipeError, ValueError):  # no reader (| head), or stdout closed: nobody to tell
        _silence_stdout()


def main(argv: list[str] | None = None) -> int:
    global _result_printed
    _result_printed = False
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except EmptyPathExit as e:  # `--out "$OUT"` with OUT unset
        return failed(argparse.Namespace(command=e.command, json=_asks_json(argv)), e.message, 2)
    except UsageExit as e:  # argparse's usage line and message were printed, and its exit code stays
        if _asks_json(argv):
            _json_error(e.message, e.code)
        raise
    if not getattr(args, "command", None):
        parser.print_help(sys.stderr)
        if _asks_json(argv):
            _json_error("no command given", 2)
        return 2
    module = importlib.import_module(args._module)
    from .._malloc import keep_large_buffers

    keep_large_buffers()  # this process is the command's: its large buffers reused, not mapped anew per query
    previous = None
    try:
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread (an embedding application): leave signals alone
        pass
    try:
        code = int(module.run(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, inside the handler below
        return code
    except BrokenPipeError:  # `bevclassic presets --json | head`: the reader has what it wanted
        _silence_stdout()
        return 1
    except BevError as e:
        return failed(args, _with_flag_hint(e, args), 1)
    except OSError as e:  # a file the command cannot read or write, named without a traceback
        where = f": {e.filename}" if e.filename else ""
        return failed(args, f"{e.strerror or e}{where}", 1)
    except MemoryError as e:  # numpy's "Unable to allocate 11.9 GiB ...": one line, not a traceback
        return failed(args, f"out of memory ({e or 'MemoryError'}); a smaller input or option is needed "
                            f"(finished files are kept)", 1)
    except KeyboardInterrupt:
        print(f"bevclassic {args.command}: interrupted", file=sys.stderr)
        if getattr(args, "json", False):
            _json_error("interrupted", 130)
        return 130
    except Terminated:
        print(f"bevclassic {args.command}: terminated (SIGTERM); finished work is kept", file=sys.stderr)
        if getattr(args, "json", False):
            _json_error("terminated (SIGTERM); finished work is kept", 143)
        return 143
    except Exception as e:  # a defect: its traceback on stderr as before, and a script reading stdout an object
        if getattr(args, "json", False):
            _json_error(f"internal error: {type(e).__name__}: {e}", 1)
        raise
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
