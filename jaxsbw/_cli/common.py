"""What every subcommand shares: `--set NAME=VALUE` overrides and one-line usage errors."""

import argparse

OUT_HELP = (
    "output directory, replaced as a whole when the run succeeds (a failed or killed run "
    "leaves it as it was): new, empty, or an earlier jaxsbw run's output; see docs/choices.md"
)


def parse_overrides(items):
    overrides = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ValueError(f"--set {item!r} is not allowed; use NAME=VALUE, e.g. --set V=20")
        try:
            overrides[name.strip()] = float(value)
        except ValueError:
            raise ValueError(f"--set {item!r}: value {value!r} is not a number") from None
    return overrides



class OneLineParser(argparse.ArgumentParser):
    """Usage errors as one line on stderr and exit status 2, like every other CLI error."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def add_set_option(parser, help: str = "override a parameter, e.g. --set V=20 (repeatable)") -> None:
    """`--set NAME=VALUE` (repeatable), read by `parse_overrides`."""
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help=help)


def strip_unit(name: str) -> str:
    """A CSV header's column name without its unit: `"t [s]"` -> `"t"`."""
    return name.split("[", 1)[0].strip()


ACCEPT_HELP = ("exit 0 even when the fit did not converge (the files are written either way; without this "
               "flag a fit that did not converge exits 1)")


def add_accept_option(parser) -> None:
    """`--accept-unconverged`: a fit that did not converge still exits 0."""
    parser.add_argument("--accept-unconverged", action="store_true", help=ACCEPT_HELP)


def convergence_status(command: str, message: str | None, accept: bool) -> int:
    """Print a fit's convergence message (one line, stderr) and return the exit status:
    0 when it converged or `accept` is set, 1 otherwise."""
    import sys

    if message is None:
        return 0
    print(f"jaxsbw {command}: {'warning' if accept else 'error'}: {message}", file=sys.stderr, flush=True)
    return 0 if accept else 1
