"""The ``d3moe-logs`` command line: one module per command, heavy imports inside the commands."""
