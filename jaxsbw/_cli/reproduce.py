"""`jaxsbw reproduce --out DIR`: the paper's tables and figures, and a report."""

from .common import OUT_HELP


def add_reproduce_parser(subparsers):
    """Add the `reproduce` sub-command to an `argparse` sub-parser collection."""
    p = subparsers.add_parser("reproduce", help="regenerate the paper's tables and figures with a report")
    p.add_argument("--out", required=True, help=OUT_HELP)
    p.add_argument("--smoke", action="store_true", help="a seconds-long version (for tests)")
    p.add_argument("--seed", type=int, default=0, help="seed of the training data and initial weights")
    p.set_defaults(run=_run)
    return p


def _run(args) -> int:
    from .._report.reproduction import reproduce

    reproduce(args.out, smoke=args.smoke, seed=args.seed, log=lambda line: print(line, flush=True), argument="--out")
    return 0
