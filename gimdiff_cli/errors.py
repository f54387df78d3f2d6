"""The one exception type that carries a message meant for the user.

Library code raises `InputError` for anything wrong with what the user gave it (a file, a value);
the command line turns it into one line on stderr and exit code 1, without a traceback. Messages
name the file and the problem: ``f"{path}: xyz has shape {shape}, want (H, W, 3)"``.
"""


class InputError(ValueError):
    """Bad input from the user: the message is complete and is shown as it is."""
