"""The files hbrl reads back, checked before they are believed: arrays, torch files, CSVs.

Every array file hbrl reads (a warm-start buffer, a checkpoint's replay arrays, a demand raster)
goes through `read_npz` or `read_npy`. Before any array is allocated, the file's structure is
checked against itself, from the zip directory and the ``.npy`` headers alone:

* the archive: a zip file of at most `MAX_MEMBERS` members, each an ``.npy`` file named once,
  stored or deflated (the two methods NumPy writes), not encrypted, the members' data not
  overlapping one another or the directory;
* each member's header (``numpy.lib.format.read_array_header_1_0`` / ``_2_0``, at most
  `MAX_HEADER` bytes): a plain dtype (booleans, numbers, text: never objects, which would mean a
  pickle, nor structured or datetime types) and a shape whose size in bytes, with the header,
  is the member's size in the zip directory; a stored member is as large as it is stored;
* inflation: a deflated member can grow at most about 1032 times (deflate's limit), and an
  archive that would inflate more than `BOMB_RATIO` times its size to more than `BOMB_BYTES` is
  refused as a zip bomb; so is one whose arrays exceed the memory available
  (`hbrl.runtime.resources.memory_limit`).

Only then are the arrays read, each into an array of its declared size; a member whose data ends
early, runs on, or fails its CRC is refused. Torch files (checkpoints, the final model) are zip
archives too, which ``torch.load`` reads without checking their CRCs: `check_zip` checks their
directory and every record's CRC first, so a flipped byte in a weight is refused, not trained on.

Every failure is a `FileCheckError` (a ``ValueError``): one line naming the file and the member
(or, for the CSV files of `hbrl.storage.io`, the line and column), which the command line reports with
exit code 2.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import math
import os
import struct
import tokenize
import zipfile
import zlib
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.lib import format as npy_format
from numpy.typing import NDArray

from hbrl.errors import FileCheckError

__all__ = ["BOMB_BYTES", "BOMB_RATIO", "MAX_HEADER", "MAX_MEMBERS", "FileCheckError", "Member",
           "check_zip", "inspect_npz", "read_npy", "read_npz", "sha256_file"]

MAX_MEMBERS = 4096  #: members of one archive (hbrl writes at most a few dozen)
MAX_HEADER = 10_000  #: bytes of one ``.npy`` header (NumPy's own default limit)
DEFLATE_RATIO = 1032  #: deflate cannot inflate a stream more than this (plus a few bytes)
BOMB_RATIO = 100  #: an archive inflating more than this many times its size ...
BOMB_BYTES = 256 * 2**20  #: ... to more than this is refused as a zip bomb
_KINDS = "biufcSU"  #: booleans, integers, floats, complex numbers, bytes and text
_CHUNK = 1 << 24


@dataclass(frozen=True)
class Member:
    """One array of an archive as its zip entry and ``.npy`` header declare it."""

    key: str  #: the array's name (the member's name without ``.npy``)
    dtype: np.dtype[Any]
    shape: tuple[int, ...]
    fortran_order: bool
    info: zipfile.ZipInfo
    header_bytes: int  #: the ``.npy`` header's length within the member

    @property
    def nbytes(self) -> int:
        return math.prod(self.shape) * self.dtype.itemsize


def _fail(where: str, msg: str, member: str | None = None) -> FileCheckError:
    if member is not None and not member.isprintable():
        member = repr(member)  # a name with control characters stays on one line
    return FileCheckError(f"{where}: {member}: {msg}" if member is not None else f"{where}: {msg}")


@contextlib.contextmanager
def _opened(source: str | Path | bytes, where: str) -> Iterator[IO[bytes]]:
    if isinstance(source, bytes):
        yield io.BytesIO(source)
        return
    try:
        fh = open(source, "rb")
    except OSError as exc:
        raise _fail(where, f"cannot read ({exc.strerror or exc})") from None
    try:
        yield fh
    finally:
        fh.close()


def _size(fh: IO[bytes]) -> int:
    pos = fh.tell()
    size = fh.seek(0, os.SEEK_END)
    fh.seek(pos)
    return size


def _header(fh: IO[bytes], where: str, member: str | None
            ) -> tuple[np.dtype[Any], tuple[int, ...], bool, int]:
    """``(dtype, shape, fortran_order, header length)`` of the ``.npy`` data at ``fh``."""
    start = fh.tell()
    try:
        version = npy_format.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = npy_format.read_array_header_1_0(fh, max_header_size=MAX_HEADER)
        elif version == (2, 0):
            shape, fortran, dtype = npy_format.read_array_header_2_0(fh, max_header_size=MAX_HEADER)
        else:
            raise ValueError(f"format version {version[0]}.{version[1]} is not supported")
    except zipfile.BadZipFile as exc:
        raise _fail(where, f"damaged ({exc})", member) from None
    except (ValueError, TypeError, SyntaxError, OverflowError, MemoryError, EOFError,
            UnicodeError, OSError, struct.error, zlib.error, tokenize.TokenError) as exc:
        # tokenize.TokenError: numpy parses the header's dict with Python's tokenizer
        why = (str(exc).splitlines() or [type(exc).__name__])[0][:200]
        raise _fail(where, f"not an .npy array ({why})", member) from None
    length = fh.tell() - start
    if dtype.hasobject:
        raise _fail(where, "holds object (pickled) arrays, which are never loaded", member)
    if dtype.kind not in _KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise _fail(where, f"dtype {dtype} is not a plain number, boolean or text type", member)
    if not isinstance(shape, tuple) or not all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
        raise _fail(where, f"shape {shape!r} is not a shape", member)
    return dtype, shape, bool(fortran), length


def inspect_npz(source: str | Path | bytes, where: str | Path | None = None) -> dict[str, Member]:
    """The members of an ``.npz`` archive, checked as the module says, without reading any array
    data. ``where`` names the file in messages (default: ``source`` when it is a path)."""
    name = str(where if where is not None else ("<bytes>" if isinstance(source, bytes) else source))
    with _opened(source, name) as fh:
        return _inspect(fh, name)[1]


def _inspect(fh: IO[bytes], where: str) -> tuple[zipfile.ZipFile, dict[str, Member]]:
    zf, infos = _zip_directory(fh, where, npy=True)
    members: dict[str, Member] = {}
    for info in infos:
        fn = info.filename
        try:
            with zf.open(info) as member:
                dtype, shape, fortran, length = _header(member, where, fn)
        except FileCheckError:
            raise
        except (zipfile.BadZipFile, OSError, EOFError, ValueError, zlib.error,
                NotImplementedError, RuntimeError) as exc:
            raise _fail(where, f"damaged ({type(exc).__name__}: {exc})", fn) from None
        m = Member(fn[:-len(".npy")], dtype, shape, fortran, info, length)
        if length + m.nbytes != info.file_size:
            raise _fail(where, f"declares {dtype} {shape} ({m.nbytes} bytes), but holds "
                               f"{info.file_size - length} bytes of data", fn)
        members[m.key] = m
    return zf, members


def _zip_directory(fh: IO[bytes], where: str, npy: bool
                   ) -> tuple[zipfile.ZipFile, list[zipfile.ZipInfo]]:
    """The zip directory of ``fh``, every entry checked (see the module); ``npy``: an ``.npz``,
    whose members must be ``.npy`` files."""
    total = _size(fh)
    try:
        zf = zipfile.ZipFile(fh)
    except zipfile.BadZipFile as exc:
        raise _fail(where, f"not a readable {'.npz ' if npy else 'zip '}archive ({exc})") from None
    except (OSError, EOFError, ValueError, struct.error, OverflowError, NotImplementedError,
            UnicodeError) as exc:
        raise _fail(where, f"not a readable {'.npz ' if npy else 'zip '}archive "
                           f"({type(exc).__name__}: {exc})") from None
    infos = zf.infolist()
    if len(infos) > MAX_MEMBERS:
        raise _fail(where, f"holds {len(infos)} members (at most {MAX_MEMBERS})")
    names = Counter(i.filename for i in infos)
    spans: list[tuple[int, int, str]] = []
    for info in infos:
        fn = info.filename
        if names[fn] > 1:
            raise _fail(where, "named twice in the archive", fn)
        if info.is_dir() or (npy and not fn.endswith(".npy")):
            raise _fail(where, "not an .npy array (an .npz holds only .npy members)", fn)
        if info.flag_bits & 0x1:
            raise _fail(where, "encrypted", fn)
        if info.compress_type == zipfile.ZIP_STORED:
            if info.file_size != info.compress_size:
                raise _fail(where, f"stored uncompressed, yet declares {info.file_size} bytes "
                                   f"from {info.compress_size} stored", fn)
        elif info.compress_type == zipfile.ZIP_DEFLATED:
            if info.file_size > DEFLATE_RATIO * info.compress_size + 1024:
                raise _fail(where, f"would inflate to {info.file_size} bytes from "
                                   f"{info.compress_size} stored, beyond what deflate can do "
                                   f"(a zip bomb?)", fn)
        else:
            raise _fail(where, f"compression method {info.compress_type} (only stored or "
                               f"deflated members are read)", fn)
        spans.append((info.header_offset, _data_end(fh, info, where), fn))
    spans.sort()
    for (_, end, fn), (start, _, _) in itertools.pairwise(spans):
        if end > start:
            raise _fail(where, "overlaps the next member (a zip bomb?)", fn)
    if spans and spans[-1][1] > zf.start_dir:
        raise _fail(where, "overlaps the zip directory", spans[-1][2])
    declared = sum(i.file_size for i in infos)
    if declared > BOMB_BYTES and declared > BOMB_RATIO * max(total, 1):
        raise _fail(where, f"would inflate to {declared} bytes from a {total}-byte file "
                           f"(more than {BOMB_RATIO} times its size: a zip bomb?)")
    _check_memory(where, declared)
    return zf, infos


def check_zip(path: str | Path) -> None:
    """Check a zip container (a torch file) as `read_npz` checks an archive, then read every
    record through its CRC (in chunks: nothing is held). Raises `FileCheckError` naming the file
    and the record."""
    name = str(path)
    with _opened(Path(path), name) as fh:
        zf, infos = _zip_directory(fh, name, npy=False)
        for info in infos:
            try:
                with zf.open(info) as member:
                    while member.read(_CHUNK):
                        pass
            except (zipfile.BadZipFile, OSError, EOFError, ValueError, zlib.error,
                    NotImplementedError, RuntimeError) as exc:
                raise _fail(name, f"damaged ({type(exc).__name__}: {exc})", info.filename) \
                    from None


def sha256_file(path: str | Path) -> str:
    """The SHA-256 of a file, read in chunks (``OSError`` as the file system raises it)."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def _data_end(fh: IO[bytes], info: zipfile.ZipInfo, where: str) -> int:
    """Where a member's compressed data ends: its local header, name, extra field and data."""
    try:
        fh.seek(info.header_offset)
        local = fh.read(30)
    except (OSError, ValueError, OverflowError) as exc:
        raise _fail(where, f"damaged ({exc})", info.filename) from None
    if len(local) != 30 or local[:4] != b"PK\x03\x04":
        raise _fail(where, "damaged (no local header where the directory points)", info.filename)
    n_name, n_extra = struct.unpack("<HH", local[26:30])
    return info.header_offset + 30 + n_name + n_extra + info.compress_size


def _check_memory(where: str, nbytes: int) -> None:
    from hbrl.errors import ConfigError
    from hbrl.runtime.resources import format_bytes, memory_limit

    try:
        limit, source = memory_limit()
    except ConfigError:
        return  # a bad HBRL_MEMORY_LIMIT is reported where the commands check it
    if limit is not None and nbytes > limit:
        raise _fail(where, f"its arrays need {format_bytes(nbytes)}, more than the memory "
                           f"available ({format_bytes(limit)}, {source})")


def _fill(fh: IO[bytes], m_dtype: np.dtype[Any], shape: tuple[int, ...], fortran: bool,
          where: str, member: str | None) -> NDArray[Any]:
    """Read exactly the declared data into a new array; anything short or beyond is refused."""
    arr = np.empty(shape, dtype=m_dtype, order="F" if fortran else "C")
    view = arr.reshape(-1, order="A").view(np.uint8) if arr.size else np.empty(0, np.uint8)
    want, got = view.size, 0
    while got < want:
        chunk = fh.read(min(_CHUNK, want - got))
        if not chunk:
            raise _fail(where, f"ends after {got} of its {want} bytes of data", member)
        view[got:got + len(chunk)] = np.frombuffer(chunk, np.uint8)
        got += len(chunk)
    if fh.read(1):
        raise _fail(where, f"holds more than its {want} bytes of data", member)
    return arr


def read_npz(source: str | Path | bytes, where: str | Path | None = None,
             keys: tuple[str, ...] | list[str] | None = None) -> dict[str, NDArray[Any]]:
    """The arrays of an ``.npz`` archive (only ``keys`` when given; missing ones are left out),
    read after `inspect_npz`'s checks. Raises `FileCheckError` naming the file and member."""
    name = str(where if where is not None else ("<bytes>" if isinstance(source, bytes) else source))
    with _opened(source, name) as fh:
        zf, members = _inspect(fh, name)
        out: dict[str, NDArray[Any]] = {}
        for key, m in members.items():
            if keys is not None and key not in keys:
                continue
            try:
                with zf.open(m.info) as data:
                    data.read(m.header_bytes)
                    out[key] = _fill(data, m.dtype, m.shape, m.fortran_order, name, m.info.filename)
            except FileCheckError:
                raise
            except (zipfile.BadZipFile, OSError, EOFError, ValueError, zlib.error,
                    NotImplementedError, RuntimeError) as exc:
                raise _fail(name, f"damaged ({type(exc).__name__}: {exc})", m.info.filename) \
                    from None
        return out


def read_npy(path: str | Path) -> NDArray[Any]:
    """The array of an ``.npy`` file, after checking that its header's dtype and shape are its
    size. Raises `FileCheckError` naming the file."""
    name = str(path)
    with _opened(Path(path), name) as fh:
        total = _size(fh)
        dtype, shape, fortran, length = _header(fh, name, None)
        nbytes = math.prod(shape) * dtype.itemsize
        if length + nbytes != total:
            raise _fail(name, f"declares {dtype} {shape} ({nbytes} bytes), but holds "
                              f"{total - length} bytes of data")
        _check_memory(name, nbytes)
        return _fill(fh, dtype, shape, fortran, name, None)
