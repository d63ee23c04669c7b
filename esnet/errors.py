"""esnet's exception types that callers catch as bad input, in a module that imports nothing heavy.

esnet.data.io and esnet.models.checkpoint raise (and re-export) them; the CLI imports them from here, so
handling them never imports torch.
"""


class DataError(Exception):
    """A data file or dataset root is missing, malformed or inconsistent; the message names the path."""


class CheckpointLoadError(ValueError):
    """The file is not a loadable, safe model checkpoint; the message names the path and the reason."""
