"""Command-line interface: ``geoanim encode | decode | eval | info``.

The CLI is an edge: it parses flags, calls the library and prints.  Errors in
input become one line ``geoanim: error: <file>: <what is wrong>`` and exit
status 2; internal errors exit 1 with a short message (the traceback only with
``--debug``).  Data goes to stdout only when stdout is the output; summaries go
to stderr.
"""

from __future__ import annotations

import sys

import click

from . import __version__
from .errors import GeoanimError, set_quiet

EXIT_OK, EXIT_INTERNAL, EXIT_BAD_INPUT = 0, 1, 2


class _State:
    debug = False


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="geoanim")
@click.option("--debug", is_flag=True, help="Show the traceback of internal errors.")
def cli(debug):
    """geoanim: skeletal animation codec with per-bone geodesic interpolation.

    Keyframes are joined by geodesics of an invariant Riemannian metric on SO(3),
    fitted per bone.  Exit status: 0 success, 2 bad input or usage, 1 internal error.
    """
    _State.debug = debug


# ---------------------------------------------------------------------------
# Commands are added below, one function each (info, encode, decode, eval).
# ---------------------------------------------------------------------------


def main(argv=None) -> int:
    """Entry point of the ``geoanim`` console script and ``python -m geoanim``."""
    try:
        cli.main(args=argv, prog_name="geoanim", standalone_mode=False)
        return EXIT_OK
    except GeoanimError as e:
        print(f"geoanim: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except click.exceptions.Exit as e:
        return e.exit_code
    except click.ClickException as e:
        # usage errors: click's own message, status 2
        e.show()
        return EXIT_BAD_INPUT
    except click.exceptions.Abort:
        print("geoanim: error: interrupted", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print("geoanim: error: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return EXIT_INTERNAL
    except MemoryError:
        print("geoanim: error: out of memory", file=sys.stderr)
        return EXIT_INTERNAL
    except Exception as e:  # internal error
        if _State.debug or "--debug" in (argv if argv is not None else sys.argv):
            raise
        print(f"geoanim: internal error: {type(e).__name__}: {e} (run with --debug for the traceback)",
              file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
