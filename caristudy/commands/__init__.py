"""The ``caristudy`` subcommands, one module per area.

``caristudy.cli`` imports a module only when its command is used, so
``caristudy --help`` stays fast and a missing optional dependency only
affects its own command.
"""
