"""The one exception type for bad input data: its message is the single line a user sees."""


class DataError(Exception):
    """Bad or missing input data. ``str(err)`` says what is wrong and what to do, naming files
    relative to the folder the user passed in."""


class OutputExistsError(DataError, FileExistsError):
    """An output folder is in the way (not empty, or not a folder)."""
