"""Loads pickles that hold only plain data, without running any code they name.

A pickle can ask the loader to import and call any global (``os.system``, ``builtins.eval``...).
RAGNet's index files are plain lists and dicts of strings and numbers, which need no global at
all, so the unpickler below refuses every global instead of trying to tell safe ones from unsafe.
(Pickle protocols 0-2 encode sets and bytes through globals, so those two types load only from
protocol 3+ files, Python 3's default.)
"""

from __future__ import annotations

import pickle
from pathlib import Path

from affgrasp_jax.data.sample import DataError


class _PlainDataUnpickler(pickle.Unpickler):
    """An unpickler that resolves no global: containers, strings and numbers only."""

    def __init__(self, file, source: Path):
        super().__init__(file)
        self._source = source

    def find_class(self, module: str, name: str):
        raise DataError(
            f"{self._source}: refused to load global {module}.{name}; only plain data "
            "(lists, dicts, tuples, strings, numbers, booleans, None) is accepted"
        )

    def persistent_load(self, pid):
        raise DataError(f"{self._source}: refused a persistent object reference {pid!r}")


def load_pickle(path: str | Path) -> object:
    """The plain-data object stored in the pickle at ``path``.

    Raises ``DataError`` naming the file when it is missing, is not a pickle, is truncated, has
    bytes after the pickle's end, or names any global (a class or function to import).
    """
    path = Path(path)
    try:
        handle = path.open("rb")
    except FileNotFoundError:
        raise DataError(f"{path}: pickle file not found") from None
    except OSError as err:
        raise DataError(f"{path}: cannot be read ({err.strerror or err})") from err
    with handle:
        try:
            obj = _PlainDataUnpickler(handle, path).load()
        except DataError:
            raise
        except EOFError:
            raise DataError(f"{path}: truncated or empty pickle") from None
        # Garbage bytes surface as many different errors (bad opcode, memo key, overflow...).
        except Exception as err:  # noqa: BLE001
            raise DataError(f"{path}: not a valid pickle ({type(err).__name__}: {err})") from None
        if handle.read(1):
            raise DataError(f"{path}: unexpected bytes after the end of the pickle")
    return obj
