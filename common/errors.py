"""Exception types shared by every node and tool.

:class:`InputError` is bad input from a user or a file (exit status 2, the
message names the file/field at fault); anything else escaping a command is
an internal failure (exit status 1).  :class:`common.messages.MessageError`
covers bad messages on the wire.
"""


class InputError(ValueError):
    """Bad arguments, configuration or input data; the message names what is wrong."""


class DeviceError(RuntimeError):
    """A camera, trigger or other device that cannot be opened or read."""
