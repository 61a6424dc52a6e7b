"""How every `python -m dap.<command>` ends on bad input: one line, no traceback.

A command's `main` is wrapped with `@command` and its parser gets `add_debug_flag`:

    @cli.command
    def main(argv=None) -> int:
        parser = argparse.ArgumentParser(...)
        cli.add_debug_flag(parser)
        ...

An error of the input -- a missing or unreadable path, a malformed data set, checkpoint,
weights file, config or KITTI download (the project's error classes are ValueErrors, or
`UserError` like dap.export.ExportError), a value the command refuses -- is printed as one
line `error: MESSAGE` on stderr and the command exits with EXIT_ERROR (1); argparse's usage
errors keep their exit 2. `--debug` re-raises it instead, with its traceback. Anything else
(TypeError, KeyError, RuntimeError, numpy's LinAlgError, ...) is a bug or a value the checks
missed, and keeps its traceback.

Called in-process (tests, dap.experiments calling dap.train), the wrapped main returns
EXIT_ERROR after printing the line, as the command would exit.
"""

from __future__ import annotations

import argparse
import functools
import sys
from collections.abc import Callable
from typing import Any

EXIT_ERROR = 1
DEBUG_FLAG = "--debug"

# OSErrors that name a path the user gave (a missing file, a folder where a file goes, ...);
# other OSErrors (a full disk, a broken pipe) keep their traceback.
PATH_ERRORS = (FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError, FileExistsError)


class UserError(Exception):
    """Bad input the user can correct; a command reports it in one line. The project's
    other error classes are ValueErrors (KittiFormatError, CheckpointError, ...)."""


class _Debug:
    on = False


class _DebugAction(argparse.Action):
    def __init__(self, option_strings: list[str], dest: str, **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, default=False, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        setattr(namespace, self.dest, True)
        _Debug.on = True


def add_debug_flag(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """`--debug`: errors of the input end with their traceback instead of one line."""
    parser.add_argument(DEBUG_FLAG, action=_DebugAction,
                        help="on an error of the input, show the Python traceback instead of the one-line message")
    return parser


def is_input_error(exc: BaseException) -> bool:
    """Whether `exc` is reported in one line (see the module docstring)."""
    if isinstance(exc, (UserError, *PATH_ERRORS)):
        return True
    if isinstance(exc, ValueError):
        import numpy as np

        return not isinstance(exc, np.linalg.LinAlgError)  # maths on values no check caught: a bug to see
    return False


def message(exc: BaseException) -> str:
    """The error as one line."""
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}"
    else:
        text = str(exc) or type(exc).__name__
    return " ".join(part.strip() for part in text.splitlines() if part.strip())


def command(main: Callable[..., int]) -> Callable[..., int]:
    """Wrap a command's main(argv) so that errors of the input end as one line and EXIT_ERROR."""

    @functools.wraps(main)
    def wrapper(*args: Any, **kwargs: Any) -> int:
        outer, _Debug.on = _Debug.on, False  # a command run inside another keeps its own flag
        try:
            return main(*args, **kwargs)
        except Exception as exc:
            if _Debug.on or not is_input_error(exc):
                raise
            print(f"error: {message(exc)}", file=sys.stderr, flush=True)
            return EXIT_ERROR
        finally:
            _Debug.on = outer

    return wrapper
