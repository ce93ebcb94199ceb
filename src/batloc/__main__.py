"""``python -m batloc``: the command line."""
from .cli import entry

entry()
