"""Command-line interface ``topopt-gran``: argument parsing and printing only."""
from topopt_gran.cli.app import main

__all__ = ["main"]
