"""The reference picture's stabilisation features, kept in a file so that later epochs do not recompute them.

Every later epoch is stabilised against the same reference picture, whose SIFT features (on the reduced
level) and Shi-Tomasi corners depend only on that picture, the stable mask and the detector's settings. They
are stored in one .npz per camera, each entry beside the key it was computed for: the picture file's SHA-256,
the mask's SHA-256, the settings and the OpenCV version. An entry whose key differs (another reference, mask or
setting), a missing or unreadable file, are recomputed and the file rewritten atomically; a folder that cannot
be written only costs the recomputation.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.fsutil import atomic_write_bytes

FORMAT_VERSION = 1
log = logging.getLogger(__name__)
Arrays = dict[str, NDArray[Any]]


def array_sha256(array: NDArray[Any] | None) -> str:
    """SHA-256 (hex) of an array's shape, type and bytes ('none' for no array)."""
    if array is None:
        return "none"
    a = np.ascontiguousarray(array)
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.data)
    return h.hexdigest()


def cached(cache: ReferenceFeatures | None, name: str, key: Callable[[], Mapping[str, Any]],
           compute: Callable[[], Arrays]) -> Arrays:
    """cache.get(name, key(), compute), or compute() when there is no cache (key() hashes masks: not then)."""
    return compute() if cache is None else cache.get(name, key(), compute)


class ReferenceFeatures:
    """Named feature arrays of one reference picture, computed once and read back from path while the key holds.

    path None: an in-memory cache only (nothing is written). Entries are dicts of arrays; key is what they
    depend on besides the picture (settings, mask hash), as JSON-serialisable values. Computed entries are
    written by save() (or on leaving a with block), all in one file write.
    """

    def __init__(self, path: Path | None, picture_sha256: str) -> None:
        self.path = path
        self.picture_sha256 = picture_sha256
        self._stored: dict[str, tuple[str, Arrays]] = self._read() if path is not None else {}
        self.hits: list[str] = []
        self.misses: list[str] = []

    def _full_key(self, name: str, key: Mapping[str, Any]) -> str:
        return json.dumps({"format_version": FORMAT_VERSION, "name": name, "picture_sha256": self.picture_sha256,
                           "opencv": cv2.__version__, **key}, sort_keys=True)

    def _read(self) -> dict[str, tuple[str, Arrays]]:
        """The file's entries ({} when it is missing or unreadable: they are rebuilt)."""
        assert self.path is not None
        if not self.path.is_file():
            return {}
        try:
            with self.path.open("rb") as handle, np.load(handle, allow_pickle=False) as z:
                index = json.loads(str(z["index"]))
                return {name: (str(entry["key"]), {a: np.array(z[f"{name}/{a}"]) for a in entry["arrays"]})
                        for name, entry in index.items()}
        except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as exc:
            log.warning("reference features %s unreadable (%s): recomputing them", self.path, exc)
            return {}

    def _write(self) -> None:
        assert self.path is not None
        index = {name: {"key": key, "arrays": sorted(arrays)} for name, (key, arrays) in self._stored.items()}
        flat: dict[str, Any] = {f"{name}/{a}": v for name, (_, arrays) in self._stored.items()
                                for a, v in arrays.items()}
        buf = io.BytesIO()
        np.savez(buf, index=np.array(json.dumps(index)), **flat)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(self.path, buf.getvalue())
        except OSError as exc:
            log.warning("reference features not kept in %s (%s): later epochs recompute them", self.path, exc)

    def get(self, name: str, key: Mapping[str, Any], compute: Callable[[], Arrays]) -> Arrays:
        """The entry name for key: the stored one when its key matches, else computed (kept by save())."""
        full = self._full_key(name, key)
        stored = self._stored.get(name)
        if stored is not None and stored[0] == full:
            self.hits.append(name)
            return stored[1]
        self.misses.append(name)
        arrays = compute()
        self._stored[name] = (full, arrays)
        return arrays

    def save(self) -> None:
        """Write the file (once, atomically) when an entry was computed since it was read."""
        if self.path is not None and self.misses:
            self._write()

    def __enter__(self) -> ReferenceFeatures:
        return self

    def __exit__(self, *exc: object) -> None:
        self.save()
