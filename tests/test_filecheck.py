"""`hbrl.storage.filecheck`: array files and torch files are checked before anything is believed.

Each test builds the bad file by hand (zip entries and ``.npy`` headers written here), so what
is checked is the file's own structure, not a copy of the reader's logic."""

from __future__ import annotations

import io
import struct
import subprocess
import sys
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch as th
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from hbrl.storage.filecheck import FileCheckError, check_zip, inspect_npz, read_npy, read_npz


def npy_bytes(a: np.ndarray, *, header: dict[str, object] | None = None) -> bytes:
    """``a`` as an ``.npy`` file; ``header`` replaces the header NumPy would write (a lie)."""
    from numpy.lib import format as fmt

    out = io.BytesIO()
    d = header or {"descr": fmt.dtype_to_descr(a.dtype), "fortran_order": False,
                   "shape": a.shape}
    fmt.write_array_header_1_0(out, d)
    out.write(np.ascontiguousarray(a).tobytes())
    return out.getvalue()


def zip_of(members: dict[str, bytes], method: int = zipfile.ZIP_STORED) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", method) as zf:
        for name, body in members.items():
            zf.writestr(name, body)
    return out.getvalue()


arrays = hnp.arrays(
    dtype=st.sampled_from([np.float32, np.float64, np.int64, np.int8, np.uint16, np.bool_,
                           np.complex64, np.dtype("<U4"), np.dtype("S3"), np.dtype(">f8")]),
    shape=hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=5))


@settings(max_examples=60, deadline=None)
@given(a=arrays, b=arrays, compressed=st.booleans(), fortran=st.booleans())
def test_a_good_archive_reads_as_numpy_reads_it(a: np.ndarray, b: np.ndarray, compressed: bool,
                                                fortran: bool) -> None:
    """Every plain dtype and shape (0-d, empty, Fortran order) reads back as ``np.load`` gives
    it, bit for bit."""
    if fortran:
        a = np.asfortranarray(a)
    out = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(out, a=a, b=b)
    raw = out.getvalue()
    got = read_npz(raw, "x.npz")
    with np.load(io.BytesIO(raw), allow_pickle=False) as npz:
        for key in ("a", "b"):
            want = npz[key]
            assert got[key].dtype == want.dtype and got[key].shape == want.shape
            assert got[key].tobytes(order="A") == want.tobytes(order="A"), key


def test_a_header_that_lies_about_the_shape_is_refused_naming_the_member() -> None:
    data = np.arange(12, dtype=np.float64)
    lie = npy_bytes(data, header={"descr": "<f8", "fortran_order": False, "shape": (10**9, 12)})
    raw = zip_of({"good.npy": npy_bytes(np.ones(3)), "obs.npy": lie})
    with pytest.raises(FileCheckError, match=r"^b\.npz: obs\.npy: declares float64 "
                                             r"\(1000000000, 12\) \(96000000000 bytes\), but "
                                             r"holds 96 bytes of data$"):
        read_npz(raw, "b.npz")
    short = npy_bytes(data, header={"descr": "<f8", "fortran_order": False, "shape": (13,)})
    with pytest.raises(FileCheckError, match=r"obs\.npy: declares float64 \(13,\) \(104 bytes"):
        read_npz(zip_of({"obs.npy": short}), "b.npz")
    other = npy_bytes(data, header={"descr": "<U100", "fortran_order": False, "shape": (12,)})
    with pytest.raises(FileCheckError, match=r"obs\.npy: declares <U100"):
        read_npz(zip_of({"obs.npy": other}, zipfile.ZIP_DEFLATED), "b.npz")


def test_nothing_is_allocated_from_a_header_alone() -> None:
    """A member whose header and zip entry both claim 8 GB of data that is not there is refused
    from the zip directory and the header, with a few kilobytes allocated."""
    body = npy_bytes(np.zeros(4), header={"descr": "<f8", "fortran_order": False,
                                          "shape": (10**9,)})
    raw = bytearray(zip_of({"obs.npy": body}))
    at = raw.rfind(b"PK\x01\x02")  # the directory says the member is as large as its header
    struct.pack_into("<I", raw, at + 24, 2**32 - 1)
    tracemalloc.start()
    try:
        with pytest.raises(FileCheckError, match=r"obs\.npy"):
            read_npz(bytes(raw), "b.npz")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 10 * 2**20, f"{peak} bytes allocated"


def test_a_zip_bomb_is_refused_before_it_inflates(tmp_path: Path) -> None:
    """300 MB of zeros deflated into about 300 kB: more than 100 times the file's size and
    above 256 MiB, refused from the directory (within deflate's own limit, so only the ratio
    tells). A directory claiming more than deflate can produce is refused too."""
    from numpy.lib import format as fmt

    path = tmp_path / "bomb.npz"
    rows = 300 * 2**20 // 40
    head = io.BytesIO()
    fmt.write_array_header_1_0(head, {"descr": "<f4", "fortran_order": False,
                                      "shape": (rows, 10)})
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf, \
            zf.open("obs.npy", "w", force_zip64=True) as fh:
        fh.write(head.getvalue())
        for _ in range(rows * 40 // 2**22):
            fh.write(bytes(2**22))
    size = path.stat().st_size
    assert size < 2**20
    tracemalloc.start()
    try:
        with pytest.raises(FileCheckError, match=r"bomb\.npz: would inflate to \d+ bytes from a "
                                                 rf"{size}-byte file .*zip bomb"):
            read_npz(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 10 * 2**20, f"{peak} bytes allocated"
    raw = bytearray(zip_of({"a.npy": npy_bytes(np.zeros(1000))}, zipfile.ZIP_DEFLATED))
    at = raw.rfind(b"PK\x01\x02")
    struct.pack_into("<I", raw, at + 24, struct.unpack_from("<I", raw, at + 20)[0] * 2000)
    with pytest.raises(FileCheckError, match=r"a\.npy: would inflate .* beyond what deflate"):
        read_npz(bytes(raw), "d.npz")


def test_pickles_foreign_members_and_overlaps_are_refused() -> None:
    out = io.BytesIO()
    np.savez(out, o=np.array([None, 1], dtype=object))
    with pytest.raises(FileCheckError, match=r"o\.npy: holds object \(pickled\) arrays"):
        read_npz(out.getvalue(), "p.npz")
    with pytest.raises(FileCheckError, match=r"notes\.txt: not an \.npy array"):
        read_npz(zip_of({"a.npy": npy_bytes(np.ones(2)), "notes.txt": b"hi"}), "f.npz")
    structured = np.zeros(2, dtype=[("x", "<f8")])
    with pytest.raises(FileCheckError, match=r"s\.npy: dtype .* is not a plain"):
        read_npz(zip_of({"s.npy": npy_bytes(structured)}), "s.npz")
    # two directory entries pointing at one member's data (an overlapping zip bomb)
    raw = bytearray(zip_of({"a.npy": npy_bytes(np.ones(2)), "b.npy": npy_bytes(np.ones(2))}))
    second = raw.rfind(b"PK\x01\x02")
    struct.pack_into("<I", raw, second + 42, 0)  # b's local header offset: a's
    with pytest.raises(FileCheckError, match=r"[ab]\.npy: (overlaps|damaged)"):
        read_npz(bytes(raw), "o.npz")


def test_damaged_data_is_refused_by_its_crc() -> None:
    raw = bytearray(zip_of({"a.npy": npy_bytes(np.arange(100, dtype=np.float64))}))
    at = bytes(raw).find(np.arange(100, dtype=np.float64).tobytes()[80:96])
    raw[at] ^= 0x10  # one bit of one number
    with pytest.raises(FileCheckError, match=r"a\.npy: damaged .*CRC"):
        read_npz(bytes(raw), "c.npz")
    for cut in (0, 10, len(raw) // 2, len(raw) - 1):
        with pytest.raises(FileCheckError, match=r"^t\.npz: "):
            read_npz(bytes(raw[:cut]), "t.npz")


def test_a_flipped_byte_in_a_torch_file_is_caught_though_torch_reads_it(tmp_path: Path) -> None:
    """``torch.load`` does not check the CRCs of its zip records: a flipped byte in a weight
    loads as another number. `check_zip` refuses the file."""
    w = th.arange(1000, dtype=th.float32)
    path = tmp_path / "m.pt"
    th.save({"w": w}, path)
    check_zip(path)  # the good file passes
    raw = bytearray(path.read_bytes())
    at = bytes(raw).find(w.numpy().tobytes()[400:416])
    raw[at + 3] ^= 0x40
    path.write_bytes(bytes(raw))
    loaded = th.load(path, weights_only=True)["w"]
    assert not th.equal(loaded, w)  # torch reads the damage as data
    with pytest.raises(FileCheckError, match=r"m\.pt: m/data/0: damaged .*CRC"):
        check_zip(path)


def test_a_member_name_with_control_characters_stays_on_one_line() -> None:
    raw = zip_of({"a\nb.npy": b"\x93NUMPY junk"})
    with pytest.raises(FileCheckError) as err:
        inspect_npz(raw, "n.npz")
    assert "\n" not in str(err.value) and "'a\\nb.npy'" in str(err.value)


def test_npy_files_are_checked_too(tmp_path: Path) -> None:
    good = tmp_path / "r.npy"
    np.save(good, np.arange(6.0).reshape(2, 3))
    np.testing.assert_array_equal(read_npy(good), np.arange(6.0).reshape(2, 3))
    bad = tmp_path / "bad.npy"
    bad.write_bytes(npy_bytes(np.ones(4), header={"descr": "<f8", "fortran_order": False,
                                                  "shape": (20, 20)}))
    with pytest.raises(FileCheckError, match=r"bad\.npy: declares float64 \(20, 20\)"):
        read_npy(bad)


def test_a_header_the_tokenizer_cannot_read_is_refused(tmp_path: Path) -> None:
    """numpy parses the header's dict with Python's tokenizer: an unclosed bracket raises its
    TokenError, which is neither a ValueError nor a SyntaxError."""
    header = b"{'descr': '<f8', 'fortran_order': False, 'shape': (3, "
    header += b" " * (118 - len(header)) + b"\n"
    bad = tmp_path / "tok.npy"
    bad.write_bytes(b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header
                    + bytes(24))
    with pytest.raises(FileCheckError, match=r"tok\.npy: not an \.npy array \(.*EOF"):
        read_npy(bad)


@pytest.mark.slow
def test_a_lying_buffer_or_raster_is_one_line_and_exit_2(tmp_path: Path) -> None:
    """Through the command line: the one error line names the file and the member."""
    buf = tmp_path / "b.npz"
    members = {"obs.npy": npy_bytes(np.zeros(4, np.float32), header={
        "descr": "<f4", "fortran_order": False, "shape": (10**12, 10)})}
    buf.write_bytes(zip_of(members))
    raster = tmp_path / "r.npy"
    raster.write_bytes(npy_bytes(np.ones(3), header={"descr": "<f8", "fortran_order": False,
                                                     "shape": (20, 20)}))
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'preset = "small"\n[env]\ndemand = "raster"\ndemand_file = "{raster}"\n')
    for args, needles in (
            (["train", "--preset", "small", "--warm-start", str(buf), "--out",
              str(tmp_path / "run")], ["b.npz", "obs.npy", "declares"]),
            (["explore", "--config", str(cfg), "--out", str(tmp_path / "x.npz")],
             ["r.npy", "declares float64 (20, 20)"])):
        r = subprocess.run([sys.executable, "-m", "hbrl.cli", *args], capture_output=True,
                           text=True, timeout=900)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1, r.stderr
        assert all(n in lines[0] for n in needles), lines[0]
