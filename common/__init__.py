"""lumocap's shared spine: messages, transport, config, camera model, sessions, markers."""

__version__ = "0.1.0"
