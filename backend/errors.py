"""The one error type the CLI shows to users as a message (never as a traceback)."""


class MapreviewError(Exception):
    """A problem with the user's input or workspace, worded for the user.

    The message names the file or object concerned and what is wrong with it, and where it
    helps, what to do about it.
    """
