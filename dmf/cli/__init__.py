"""The `dmf` console script: a thin dispatcher over dmf/cli/commands/* (the top layer: nothing in the library
imports it).

Every user error (DmfInputError) becomes one line on stderr and exit code 2, without a traceback.
"""
from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
import warnings

import dmf.cli.commands as commands
from dmf import __version__
from dmf.errors import DmfInputError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dmf", description="Deep Medial Fields and Backface Distance Fields in JAX.")
    parser.add_argument("--version", action="version", version=f"dmf {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"dmf.cli.commands.{info.name}")
        module.register(sub)
    return parser


def _short_warning(message, category, filename, lineno, file=None, line=None):
    return f"dmf: warning: {message}\n"


def main(argv: list[str] | None = None) -> int:
    warnings.formatwarning = _short_warning
    warnings.filterwarnings("ignore", message=".*JAXopt is no longer maintained.*", category=DeprecationWarning)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        rc = args.func(args)
    except DmfInputError as e:
        print(f"dmf: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dmf: interrupted", file=sys.stderr)
        return 130
    except FloatingPointError as e:
        # A run whose loss became NaN or inf (training.run_loop): the run failed, the input was fine.
        print(f"dmf: error: training diverged: {e}", file=sys.stderr)
        return 1
    return int(rc or 0)

