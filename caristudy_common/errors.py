"""Errors shared by every package.

``BadInput`` marks a problem with what the user gave us (a file, a parameter,
a form field).  Its message names the bad value; the command line prints it on
one line and exits with code 2, as ../shared/DESIGN.md requires.
"""


class BadInput(ValueError):
    """Invalid user input; the message names the offending value or file."""
