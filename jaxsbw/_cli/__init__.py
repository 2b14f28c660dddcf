"""The `jaxsbw` command line, one module per subcommand."""

from .main import build_parser as build_parser, main as main
