"""The `jaxsbw` command line. Errors print one line and exit non-zero, never a traceback.

Each subcommand lives in its own module of this package; this one only assembles them.
"""

import sys

from .._config import VERSION
from .common import OneLineParser
from .fit import add_fit_parser
from .handling import add_handling_parser
from .reproduce import add_reproduce_parser
from .response import add_response_parser
from .simulate import add_simulate_parser
from .sweep import add_sweep_parser
from .train import add_train_parser
from .tune import add_tune_parser


def build_parser():

    parser = OneLineParser(prog="jaxsbw", description="Steer-by-wire road-feel simulator")
    parser.add_argument("--version", action="version", version=f"jaxsbw {VERSION}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    for add in (add_simulate_parser, add_train_parser, add_fit_parser, add_sweep_parser, add_reproduce_parser,
                add_response_parser, add_handling_parser, add_tune_parser):
        add(sub)
    return parser


def main(argv=None) -> int:
    from .._errors import SimulationError

    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse has printed its one-line usage error
        return int(e.code or 0)
    try:
        return int(args.run(args) or 0)
    except (ValueError, OSError, RuntimeError, ImportError, ArithmeticError, MemoryError) as e:
        message = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if isinstance(e, SimulationError):
            # The API's advice, in the command's words (or none where the command has no such option).
            advice = "; pass throw=False to get the trajectory with its status"
            message = message.replace(advice, "; pass --no-throw to write the outputs with the failure recorded"
                                      if hasattr(args, "throw") else "")
        print(f"jaxsbw {args.command}: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"jaxsbw {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
