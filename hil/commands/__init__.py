"""The ``hil`` subcommands, one module each (run, node, view, compare, export, identify,
campaign): each adds its parser (``add_parser``) and turns the parsed arguments into a
call of the package that does the work, printing the outcome in a few lines.

May import every other package of hil; only hil.cli imports it.
"""
