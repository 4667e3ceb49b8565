"""The ``bb`` command line: a thin typer layer over :mod:`pipeline.store.stages`."""
