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
