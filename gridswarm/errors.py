"""The project's own error types. The CLI turns these (and only these) into a one-line message and
exit status 2; anything else is a bug and keeps its traceback."""


class GridswarmError(Exception):
    """Base of every error the project raises on purpose: bad input, a run that cannot go on."""


class InputError(GridswarmError, ValueError):
    """A value given by the user (a CLI option, a set point, a link command) is out of range or malformed."""


class ModelError(GridswarmError, ValueError):
    """The case cannot be modelled as given (a device without the parameters its level needs, a
    power flow without a voltage reference or without convergence, an ill-posed network)."""


class RunError(GridswarmError, RuntimeError):
    """A run could not start or could not finish: a process died, a peer never came up, a solver gave up."""
