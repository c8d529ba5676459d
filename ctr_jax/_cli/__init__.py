"""The `ctr-jax` command line (typer)."""

from ._app import main as main
