"""handplan: planning and control for underactuated adaptive robot hands."""

__version__ = "0.1.0"
