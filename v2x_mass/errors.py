"""The one base of every error that bad input raises (arguments, files, keys, checkpoints,
specs): a `UserError` becomes one line and exit code 2 (`tools.exits`); anything else is a bug
and keeps its traceback. Each error also keeps the builtin base it always had (`ValueError`,
`RuntimeError`), so code that catches those still does."""


class UserError(Exception):
    """Bad input: its message is the one line a user sees."""
