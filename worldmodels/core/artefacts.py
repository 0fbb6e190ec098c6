"""Artefact I/O: every file a stage writes is self-describing, atomic and checked on reading.

Stages pass artefacts through compressed `.npz` files (thesis 3.1.1: "NumPy's compressed .npz
format was ultimately chosen"). Each file

- is written to a temporary name in the same folder and renamed into place, so a crash, Ctrl-C or
  a full disk never leaves a file that looks complete;
- holds a `settings` entry, the JSON of the settings that produced it, so a later stage can rebuild
  what made it and say which setting disagrees;
- is read with `allow_pickle=False` and checked against a schema (keys, dtypes, shapes) whose
  errors name the file and the key.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import math
import os
import re
import struct
import zipfile
import zlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from worldmodels.core.errors import UserError

try:  # ISA-L's deflate: the same format as zlib's, several times faster
    from isal import isal_zlib as _zlib
except ImportError:  # pragma: no cover - isal is a dependency, but zlib will do
    _zlib = zlib

TEMPORARY_SUFFIX = ".tmp"

# A dimension of a schema is an int (exact), None (any), or a symbol such as "T" or "T+1" that must
# take the same value everywhere in one file.
Dim = int | str | None
_SYMBOL = re.compile(r"^([A-Za-z_]\w*)(?:\s*\+\s*(\d+))?$")


@dataclass(frozen=True)
class Field:
    """One array of a schema: its dtype (None = any) and shape (None = any rank)."""

    dtype: np.dtype | type | None
    shape: tuple[Dim, ...] | None


Schema = Mapping[str, Field]


def _describe_os_error(path: Path, error: OSError) -> str:
    if error.errno == errno.ENOSPC:
        return f"{path}: disk full while writing; free space and rerun (completed files are kept)"
    if error.errno == errno.EFBIG:
        return f"{path}: larger than the file-size limit (ulimit -f); raise it and rerun (completed files are kept)"
    if error.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return f"{path}: cannot write ({error.strerror}); choose a writable --data_dir"
    return f"{path}: cannot write ({error.strerror or error})"


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success rename it onto `path` (atomic on POSIX).

    On any failure the temporary file is removed and `path` is untouched; an `OSError` (a full disk,
    no permission) becomes a `UserError` naming the file.
    """
    path = Path(path)
    temporary = path.with_name(f".{path.name}.{os.getpid()}{TEMPORARY_SUFFIX}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        yield temporary
        os.replace(temporary, path)
    except OSError as error:
        raise UserError(_describe_os_error(path, error)) from error
    finally:
        with contextlib.suppress(FileNotFoundError):
            temporary.unlink()


def remove_temporaries(folder: str | os.PathLike) -> int:
    """Delete temporary files left in `folder` by interrupted writers (not those of another process
    still running, whose id the name carries); return how many."""
    count = 0
    for stale in Path(folder).glob(f".*{TEMPORARY_SUFFIX}"):
        pid = stale.name[:-len(TEMPORARY_SUFFIX)].rsplit(".", 1)[-1]
        if pid.isdigit() and int(pid) != os.getpid() and _alive(int(pid)):
            continue
        with contextlib.suppress(FileNotFoundError):
            stale.unlink()
            count += 1
    return count


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    return True


def save_npz(path: str | os.PathLike, arrays: Mapping[str, np.ndarray], settings: Mapping) -> Path:
    """Write `arrays` and the JSON of `settings` to `path` as a compressed `.npz`, atomically."""
    if "settings" in arrays:
        raise ValueError("'settings' is reserved for the settings entry")
    path = Path(path)
    payload = {key: np.asarray(value) for key, value in arrays.items()}
    payload["settings"] = np.asarray(json.dumps(settings, sort_keys=True))
    for key, value in payload.items():
        if value.dtype == object:
            raise ValueError(f"{path}: array {key!r} has dtype object, which would need pickle")
    with atomic_write(path) as temporary:
        with open(temporary, "wb") as file:
            _write_npz(file, payload)
            file.flush()
            os.fsync(file.fileno())
    return path


# The zip entries get a fixed timestamp (1980-01-01, the zip format's epoch), so that the same arrays
# always give the same bytes: the same seed, the same artefacts.
_DOS_DATE, _DOS_TIME = (1 << 5) | 1, 0
_ZIP32_LIMIT = 0xFFFFFFFF


def _deflate(data) -> bytes:
    """Raw deflate at level 1, with ISA-L when it is installed (about 5x faster than zlib, same format)."""
    compressor = _zlib.compressobj(1, _zlib.DEFLATED, -15)
    return compressor.compress(data) + compressor.flush()


def _write_npz(file, payload: Mapping[str, np.ndarray]) -> None:
    """Write `np.savez_compressed`'s format (a zip of deflated `KEY.npy` entries) to `file`.

    Level-1 deflate: at savez_compressed's level 6, compressing a Take Cover rollout costs more than
    playing it; level 1 is about 3x faster (ISA-L another 5x) for files about 15% larger. The zip
    container is written here because `zipfile` cannot take data deflated elsewhere.
    """
    entries, offset = [], 0
    for key, value in payload.items():
        buffer = io.BytesIO()
        np.lib.format.write_array(buffer, value, allow_pickle=False)
        raw = buffer.getbuffer()
        packed = _deflate(raw)
        name = f"{key}.npy".encode()
        if max(len(raw), len(packed), offset) >= _ZIP32_LIMIT:
            raise ValueError(f"array {key!r} is too large for this writer ({len(raw)} bytes)")
        crc = zlib.crc32(raw)
        header = struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 8, _DOS_TIME, _DOS_DATE, crc, len(packed),
                             len(raw), len(name), 0)
        file.write(header + name)
        file.write(packed)
        entries.append((name, crc, len(packed), len(raw), offset))
        offset += len(header) + len(name) + len(packed)
    directory = b"".join(
        struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, 8, _DOS_TIME, _DOS_DATE, crc, packed, raw,
                    len(name), 0, 0, 0, 0, 0o644 << 16, local) + name
        for name, crc, packed, raw, local in entries)
    file.write(directory)
    file.write(struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(entries), len(entries), len(directory),
                           offset, 0))


def load_npz(path: str | os.PathLike, schema: Schema | None = None) -> dict:
    """Read every array of `path` (never unpickling) and check it against `schema`.

    Returns a dict of arrays with `settings` decoded from JSON (an empty dict if absent). Raises
    `UserError` naming the file (and the key) if it is missing, corrupt or does not fit `schema`.
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: file not found")
    try:
        with np.load(path, allow_pickle=False) as npz:
            data = {key: npz[key] for key in npz.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as error:
        raise UserError(f"{path}: corrupt or unreadable .npz ({error})") from error
    try:
        data["settings"] = json.loads(str(data["settings"])) if "settings" in data else {}
    except json.JSONDecodeError as error:
        raise UserError(f"{path}: the 'settings' entry is not valid JSON ({error})") from error
    if schema is not None:
        check_schema(path, data, schema)
    return data


def check_schema(path: str | os.PathLike, data: Mapping[str, np.ndarray], schema: Schema) -> dict[str, int]:
    """Check keys, dtypes and shapes of `data` against `schema`; return the bound symbols."""
    bound: dict[str, int] = {}
    for key, spec in schema.items():
        if key not in data:
            raise UserError(f"{path}: missing key {key!r} (expected {sorted(schema)})")
        value = data[key]
        if spec.dtype is not None and value.dtype != np.dtype(spec.dtype):
            raise UserError(f"{path}: key {key!r} has dtype {value.dtype}, expected {np.dtype(spec.dtype)}")
        if spec.shape is None:
            continue
        if value.ndim != len(spec.shape):
            raise UserError(f"{path}: key {key!r} has shape {value.shape}, expected {_format(spec.shape)}")
        for size, dim in zip(value.shape, spec.shape, strict=True):
            if not _dim_matches(size, dim, bound):
                raise UserError(
                    f"{path}: key {key!r} has shape {value.shape}, expected {_format(spec.shape)}"
                    + (f" with {_bindings(bound)}" if bound else "")
                )
    return bound


def check_headers(path: str | os.PathLike, schema: Schema) -> dict[str, int]:
    """Check the keys, dtypes and shapes of the `.npz` at `path` against `schema` from the arrays'
    headers alone (their data is not decompressed), so that every input file can be checked before
    a stage starts its work; returns the bound symbols. A problem is a UserError naming the file."""
    headers = array_headers(path, list(schema))
    arrays: dict[str, np.ndarray] = {}
    for key, (shape, dtype) in headers.items():
        if dtype.hasobject:
            raise UserError(f"{path}: key {key!r} holds Python objects (dtype {dtype}), which are never unpickled")
        # A zero-strided stand-in of the right dtype and shape, for check_schema.
        arrays[key] = np.lib.stride_tricks.as_strided(np.zeros(1, dtype), shape, (0,) * len(shape))
    return check_schema(path, arrays, schema)


def array_headers(path: str | os.PathLike, keys: list[str] | None = None) -> dict[str, tuple[tuple, np.dtype]]:
    """(shape, dtype) of the arrays `keys` (default: all) of the `.npz` at `path`, read from their
    headers without decompressing their data; a missing key or an unreadable file is a UserError."""
    headers = {}
    try:
        with zipfile.ZipFile(path) as archive:
            names = [name[:-4] for name in archive.namelist() if name.endswith(".npy")]
            for key in names if keys is None else keys:
                if key not in names:
                    raise UserError(f"{path}: missing key {key!r} (expected {sorted(keys or names)})")
                with archive.open(f"{key}.npy") as file:
                    major, _ = np.lib.format.read_magic(file)
                    read_header = (np.lib.format.read_array_header_1_0 if major == 1
                                   else np.lib.format.read_array_header_2_0)
                    shape, _, dtype = read_header(file)
                headers[key] = (shape, dtype)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as error:
        raise UserError(f"{path}: corrupt or unreadable .npz ({error})") from error
    return headers


def _dim_matches(size: int, dim: Dim, bound: dict[str, int]) -> bool:
    if dim is None:
        return True
    if isinstance(dim, int):
        return size == dim
    match = _SYMBOL.match(dim)
    if match is None:
        raise ValueError(f"bad schema dimension {dim!r}")
    name, plus = match.group(1), int(match.group(2) or 0)
    if name not in bound:
        bound[name] = size - plus
        return bound[name] >= 0
    return size == bound[name] + plus


def _format(shape: tuple[Dim, ...]) -> str:
    return "(" + ", ".join("*" if dim is None else str(dim) for dim in shape) + ")"


def _bindings(bound: Mapping[str, int]) -> str:
    return ", ".join(f"{name}={value}" for name, value in bound.items())


def without_nan(obj):
    """`obj` (nested dicts and lists) with every NaN as None, JSON's null."""
    if isinstance(obj, dict):
        return {k: without_nan(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [without_nan(v) for v in obj]
    return None if isinstance(obj, float) and math.isnan(obj) else obj


def write_json(path: str | os.PathLike, obj) -> Path:
    """Write `obj` as indented JSON to `path`, atomically."""
    path = Path(path)
    with atomic_write(path) as temporary:
        temporary.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")
    return path


def read_json(path: str | os.PathLike):
    """Read a JSON file; a missing or malformed one is a `UserError` naming it."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError as error:
        raise UserError(f"{path}: file not found") from error
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise UserError(f"{path}: unreadable JSON ({error})") from error


def trained_epochs(path: str | os.PathLike) -> int:
    """The `epoch` setting recorded in a trained model's file (0 if there is none), read without
    loading its weights."""
    try:
        with np.load(path, allow_pickle=False) as npz:
            return int(json.loads(str(npz["settings"])).get("epoch", 0))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile, json.JSONDecodeError):
        return 0
