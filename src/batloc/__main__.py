"""``python -m batloc``: the command line."""
from .cli import entry

if __name__ == "__main__":  # not when a worker process re-imports the main module (Dask, multiprocessing spawn)
    entry()
