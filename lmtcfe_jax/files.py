"""Reading the library's .npz files (trees, policies) without ever running code from them."""

from __future__ import annotations

import os
import zipfile

import numpy as np


def read_arrays(path: str | os.PathLike, error: type[Exception], kind: str) -> dict[str, np.ndarray]:
    """Every array of the .npz at ``path``, read with pickle disabled. A missing file raises
    FileNotFoundError; one that is not a readable .npz raises ``error`` naming ``kind``."""
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as err:
        raise error(f"{path}: not a readable {kind} file ({err})") from err
