"""The export step's own failure: a file that cannot be written or does not verify."""


class ExportError(Exception):
    pass
