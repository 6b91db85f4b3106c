"""The .wct contract: layout facts, atomic writes, and refusal of damaged files."""

from __future__ import annotations

import hashlib
import json
import os
import struct
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.encoder.strategies import make_data
from wavetex.encoder.container import (
    ALIGN,
    FORMAT_VERSION,
    HEADER,
    PAGE_DIGEST_BYTES,
    PAGE_SIZES,
    Container,
    page_digests,
    page_size_for,
    parse_manifest,
)
from wavetex.encoder.decoder import TreeReader, decode
from wavetex.encoder.encoding import EncodeOptions, encode
from wavetex.encoder.errors import ContainerError, UnsupportedVersion
from wavetex.encoder.tree import WORD_BITS


@pytest.fixture(scope="module")
def wct_bytes(tmp_path_factory) -> bytes:
    data = make_data((45, 70), 3, "uint8", "smooth", 11)
    path = tmp_path_factory.mktemp("c") / "x.wct"
    encode(data, EncodeOptions(target_psnr=45, quant="u8", base_levels=2)).write(str(path))
    return path.read_bytes()


def _open_and_read(raw: bytes) -> None:
    c = Container.from_buffer(raw)
    decode(c)


def test_layout_follows_the_contract(wct_bytes):
    c = Container.from_buffer(wct_bytes)
    m = c.manifest
    z = 1 << m.dims
    assert m.level_nodes[0] == (z, z + int(np.prod(m.level_shape(m.base_levels))))
    for (_, end), (start, _) in zip(m.level_nodes, m.level_nodes[1:], strict=False):
        assert end == start  # breadth-first: one level after the other
    assert m.texture_width & (m.texture_width - 1) == 0
    for name, spec in m.blobs.items():
        assert spec.offset % ALIGN == 0
        assert c.blob(name).nbytes == spec.nbytes
    reader = TreeReader(c)
    assert (reader.pointer[:z] == 0).all()  # the zero group has no children
    assert (reader.coeffs[:z] == 0).all()
    # levels b..d are a byte prefix of each node texture
    for t in m.coeff_textures:
        spec = m.blobs[t.blob]
        assert len(spec.level_ranges) == t.levels
        assert spec.level_ranges[0][0] == z * t.components * np.dtype(spec.dtype).itemsize
        for (_, end), (start, _) in zip(spec.level_ranges, spec.level_ranges[1:], strict=False):
            assert end == start
    assert m.blobs["children"].gl_internal_format == "RG32UI"
    assert m.coeff_textures[0].components == 3  # opponent luma: 3 details in an RGB texture
    assert m.blobs["coeffs0"].gl_internal_format == "RGB8I"
    assert m.color_transform == "opponent"


def test_children_follow_their_parents_in_order(wct_bytes):
    """Each level's stored groups are its parents' children, in parent order (Z-order),
    and the rank in the children texture counts the parents before each word."""
    c = Container.from_buffer(wct_bytes)
    reader = TreeReader(c)
    m = reader.m
    z = 1 << m.dims
    for (start, end), (nstart, nend) in zip(m.level_nodes, m.level_nodes[1:], strict=False):
        ptr = reader.pointer[start:end]
        stored = ptr[ptr != 0]
        assert (np.diff(stored) == z).all()
        if stored.size:
            assert stored[0] == nstart and stored[-1] + z == nend
    words = c.blob("children").reshape(-1, 2)[: -(-m.inner_node_count // WORD_BITS)]
    popcounts = [bin(int(w)).count("1") for w in words[:, 0]]
    assert list(words[:, 1]) == list(np.cumsum([0, *popcounts[:-1]]))


def test_round_trip_through_a_file_is_bit_identical(tmp_path, wct_bytes):
    c = Container.from_buffer(wct_bytes)
    path = tmp_path / "again.wct"
    enc_blobs = {name: c.blob(name) for name in c.manifest.blobs}
    from wavetex.encoder.container import write_container

    write_container(path, c.manifest, enc_blobs)
    assert path.read_bytes() == wct_bytes
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind


@given(cut=st.integers(0, 10**9))
def test_truncated_files_are_refused(wct_bytes, cut):
    n = cut % len(wct_bytes)
    with pytest.raises(ContainerError):
        _open_and_read(wct_bytes[:n])


@given(pos=st.integers(0, 10**9), flip=st.integers(1, 255))
def test_any_changed_byte_is_refused(wct_bytes, pos, flip):
    raw = bytearray(wct_bytes)
    raw[pos % len(raw)] ^= flip
    with pytest.raises(ContainerError):
        _open_and_read(bytes(raw))


def _manifest_json(raw: bytes) -> dict:
    return json.loads(raw[HEADER.size : HEADER.size + struct.unpack_from("<Q", raw, 24)[0]])


def _with_manifest(raw: bytes, manifest: dict, version: int) -> bytes:
    """``raw`` with its manifest replaced (same length, space-padded) and the header's
    version and manifest hash rewritten: a file another build could have written."""
    size = struct.unpack_from("<Q", raw, 24)[0]
    text = json.dumps(manifest, separators=(",", ":")).encode()
    assert len(text) <= size
    text = text + b" " * (size - len(text))
    out = bytearray(raw)
    out[HEADER.size : HEADER.size + size] = text
    struct.pack_into("<I", out, 8, version)
    out[32:64] = hashlib.sha256(text).digest()
    return bytes(out)


def test_unknown_version_is_refused_by_name(wct_bytes):
    raw = bytearray(wct_bytes)
    struct.pack_into("<I", raw, 8, 99)
    with pytest.raises(UnsupportedVersion, match=f"version 99; this build reads {FORMAT_VERSION}"):
        Container.from_buffer(bytes(raw))
    manifest = _manifest_json(wct_bytes)
    for version in (FORMAT_VERSION + 1, 1, "3", True):  # version 6 (a later build), ...
        with pytest.raises(UnsupportedVersion, match=f"version {version!r}"):
            parse_manifest({**manifest, "version": version})
    with pytest.raises(UnsupportedVersion, match="version 6; this build reads 5 \\(and 2, 3, 4\\)"):
        Container.from_buffer(_with_manifest(wct_bytes, {**manifest, "version": 6}, 6))


def _without_pages(manifest: dict) -> dict:
    """A version 4 manifest as version 3 wrote it: no page size, no page digests."""
    blobs = {n: {k: v for k, v in b.items() if k != "pages"} for n, b in manifest["blobs"].items()}
    return {**{k: v for k, v in manifest.items() if k != "page_size"}, "blobs": blobs}


def test_page_digests_cover_every_blob(wct_bytes):
    """Version 4: one truncated sha256 per page of every blob, the last page shorter; a
    page's bytes check against it, a changed byte names its page."""
    c = Container.from_buffer(wct_bytes)
    m = c.manifest
    total = sum(spec.nbytes for spec in m.blobs.values())
    assert m.version == 5 and m.page_size == page_size_for(total) == PAGE_SIZES[0] == 512
    small = 128  # smaller pages: a changed byte names its page
    for name, spec in m.blobs.items():
        data = bytes(c.blob_bytes(name))
        assert spec.pages == page_digests(data, m.page_size)
        assert len(spec.pages) == 2 * PAGE_DIGEST_BYTES * -(-spec.nbytes // m.page_size)
        assert spec.page_digest(0) == hashlib.sha256(data[:512]).hexdigest()[:32]
        assert spec.check_pages(0, data, m.page_size) is None
        pages = page_digests(data, small)
        other = type(spec)(**{**spec.__dict__, "pages": pages})
        bad = bytearray(data)
        bad[-1] ^= 1
        assert other.check_pages(0, bad, small) == (len(data) - 1) // small


def test_page_digests_that_do_not_match_the_bytes_are_refused(wct_bytes):
    """A file whose sha256 is right but whose page digests are not (what a partial
    reader would refuse) is refused on the blob's first access, as on upload."""
    manifest = _manifest_json(wct_bytes)
    pages = manifest["blobs"]["coeffs0"]["pages"]
    wrong = ("1" if pages[0] == "0" else "0") + pages[1:]
    blobs = {**manifest["blobs"], "coeffs0": {**manifest["blobs"]["coeffs0"], "pages": wrong}}
    c = Container.from_buffer(
        _with_manifest(wct_bytes, {**manifest, "blobs": blobs}, FORMAT_VERSION)
    )
    with pytest.raises(ContainerError, match="blob coeffs0: its page digests do not match"):
        c.blob_bytes("coeffs0")


def test_page_fields_are_checked(wct_bytes):
    manifest = _manifest_json(wct_bytes)
    blobs = manifest["blobs"]
    base = blobs["base"]
    for change in [
        {"page_size": 3000},
        {"page_size": 1 << 25},
        {"page_size": 256},
        {"page_size": "65536"},
        {"blobs": {**blobs, "base": {**base, "pages": base["pages"][:-2]}}},
        {"blobs": {**blobs, "base": {**base, "pages": base["pages"] + "00" * 16}}},
        {"blobs": {**blobs, "base": {**base, "pages": base["pages"].upper()}}},
        {"blobs": {**blobs, "base": {**base, "pages": 7}}},
        {"blobs": {**blobs, "base": {**base, "sha256": base["sha256"][:-1]}}},
    ]:
        with pytest.raises(ContainerError):
            parse_manifest({**manifest, **change})
    assert parse_manifest(manifest).page_size == 512


def test_the_page_size_keeps_the_digests_small():
    """512 B pages up to 1 MiB of blobs, 4 KiB from 8 MiB to 128 MiB of blobs, then 16 KiB: the
    digests of a 12 GiB container stay within 1/512 of it (24 MiB), within
    MAX_MANIFEST_BYTES with room to spare."""
    from wavetex.encoder.container import MAX_MANIFEST_BYTES

    assert page_size_for(0) == page_size_for(1 << 20) == 512 and page_size_for(2 << 20) == 1024
    assert page_size_for(8 << 20) == page_size_for(128 << 20) == 4096
    assert page_size_for(129 << 20) == page_size_for(12 << 30) == 16384
    for total in (1, 5 << 20, 300 << 20, 12 << 30, 1 << 40):
        digests = -(-total // page_size_for(total)) * 32
        assert digests <= max(64 << 10, total // 128)
    assert -(-(12 << 30) // page_size_for(12 << 30)) * 32 + (1 << 20) < MAX_MANIFEST_BYTES


def test_version_3_reads_without_page_digests(wct_bytes):
    """A version 3 file (no page_size, no page digests) reads and decodes as before; a
    version 3 manifest with page digests, or a version 4 one without, is refused."""
    assert FORMAT_VERSION == 5
    manifest = _manifest_json(wct_bytes)
    old = _without_pages(manifest)
    c = Container.from_buffer(_with_manifest(wct_bytes, {**old, "version": 3}, 3))
    assert c.manifest.version == 3 and c.manifest.page_size == 0
    assert all(spec.pages == "" for spec in c.manifest.blobs.values())
    assert "page_size" not in c.manifest.to_json()
    assert np.array_equal(decode(c), decode(Container.from_buffer(wct_bytes)))
    with pytest.raises(ContainerError, match="page digests"):
        parse_manifest({**manifest, "version": 3, "page_size": 0})
    with pytest.raises(ContainerError, match="page_size"):
        parse_manifest({**old, "version": 4})


def test_version_2_reads_as_no_transform_and_no_nodata(wct_bytes):
    """A version 2 file (no transform, no nodata field) reads and decodes as before."""
    manifest = _without_pages(_manifest_json(wct_bytes))
    assert manifest["transform"] == {"type": "none"} and manifest["nodata"] is None
    old = {k: v for k, v in manifest.items() if k not in ("transform", "nodata")}
    raw = _with_manifest(wct_bytes, {**old, "version": 2}, 2)
    c = Container.from_buffer(raw)
    assert c.manifest.version == 2 and c.manifest.transform == {"type": "none"}
    assert c.manifest.nodata is None and c.manifest.data_channels == c.manifest.channels
    assert np.array_equal(decode(c), decode(Container.from_buffer(wct_bytes)))
    with pytest.raises(ContainerError, match="header version 4 != manifest version 2"):
        Container.from_buffer(_with_manifest(wct_bytes, {**old, "version": 2}, 4))
    with pytest.raises(ContainerError, match="transform"):  # version 3 needs both fields
        parse_manifest({**old, "version": 3})


def test_transform_and_nodata_fields_are_checked(wct_bytes):
    manifest = _manifest_json(wct_bytes)
    assert parse_manifest(manifest).data_channels == 3
    for field, value in [
        ("transform", {"type": "log"}),
        ("transform", {"type": "asinh"}),
        ("transform", {"type": "asinh", "scale": -1.0}),
        ("transform", {"type": "asinh", "scale": float("inf")}),
        ("nodata", {"value": float("nan")}),
        ("nodata", {"value": "-32768"}),
        ("nodata", {"value": 1.0, "mask": 3}),
        ("nodata", -32768),
        ("nodata", {"value": -32768.0}),  # no "valid" channel: channel 2 is data
    ]:
        with pytest.raises(ContainerError):
            parse_manifest({**manifest, field: value})
    asinh = parse_manifest({**manifest, "transform": {"type": "asinh", "scale": 2}})
    assert asinh.transform == {"type": "asinh", "scale": 2.0}


def test_inconsistent_manifest_is_refused(wct_bytes):
    size = struct.unpack_from("<Q", wct_bytes, 24)[0]
    manifest = json.loads(wct_bytes[HEADER.size : HEADER.size + size])
    for field, value in [
        ("node_count", 5),
        ("texture_width", 48),
        ("levels", 2),
        ("level_nodes", [[1, 2]]),
        ("shape", [0, 3]),
    ]:
        with pytest.raises(ContainerError):
            parse_manifest({**manifest, field: value})


def test_missing_or_foreign_files_are_refused(tmp_path):
    with pytest.raises(ContainerError, match="cannot read"):
        Container.open(tmp_path / "nope.wct")
    (tmp_path / "x.wct").write_bytes(b"PNG not a container" * 10)
    with pytest.raises(ContainerError, match="bad magic"):
        Container.open(tmp_path / "x.wct")


def _rewritten(raw: bytes, manifest: dict, children: np.ndarray | None = None) -> bytes:
    """``raw`` with another manifest (any length up to the first blob) and, optionally,
    other child words; every sha256 fixed up, so only the tree's structure is wrong."""
    out = bytearray(raw)
    spec = manifest["blobs"]["children"]
    if children is not None:
        data = np.ascontiguousarray(children, "<u4").tobytes()
        assert len(data) == spec["nbytes"]
        out[spec["offset"] : spec["offset"] + spec["nbytes"]] = data
        spec["sha256"] = hashlib.sha256(data).hexdigest()
    old_size = struct.unpack_from("<Q", raw, 24)[0]
    text = json.dumps(manifest, separators=(",", ":")).encode()
    first_blob = min(s["offset"] for s in manifest["blobs"].values())
    assert HEADER.size + len(text) <= first_blob
    out[HEADER.size : HEADER.size + max(old_size, len(text))] = bytes(max(old_size, len(text)))
    out[HEADER.size : HEADER.size + len(text)] = text
    struct.pack_into("<Q", out, 24, len(text))
    out[32:64] = hashlib.sha256(text).digest()
    return bytes(out)


def _structural_corruptions(raw: bytes) -> dict[str, bytes]:
    manifest = _manifest_json(raw)
    spec = manifest["blobs"]["children"]
    words = np.frombuffer(raw, "<u4", spec["nbytes"] // 4, spec["offset"]).reshape(-1, 2)
    n = -(-manifest["inner_node_count"] // WORD_BITS)
    assert n >= 2  # the fixture has a tree to corrupt
    ones = words.copy()
    ones[n - 1] = (0xFFFFFFFF, 0x7FFFFFFF)
    shifted = words.copy()
    shifted[1:n, 1] += 3
    out = {
        "mask all ones, rank 0x7fffffff": _rewritten(raw, json.loads(json.dumps(manifest)), ones),
        "ranks shifted by 3": _rewritten(raw, json.loads(json.dumps(manifest)), shifted),
    }
    for label, end in [("base end 10**12", 10**12), ("base end -100", -100)]:
        m = json.loads(json.dumps(manifest))
        m["blobs"]["base"]["level_ranges"][-1][1] = end
        out[label] = _rewritten(raw, m)
    m = json.loads(json.dumps(manifest))
    ranges = m["blobs"]["coeffs0"]["level_ranges"]
    ranges[0], ranges[-1] = ranges[-1], ranges[0]  # within the blob, not ascending
    out["coeffs0 ranges out of order"] = _rewritten(raw, m)
    m = json.loads(json.dumps(manifest))
    m["blobs"]["children"]["level_ranges"][0][1] += 8  # one word more than the level
    out["children range past its level"] = _rewritten(raw, m)
    return out


def test_the_unchanged_rewrite_still_opens(wct_bytes):
    _open_and_read(_rewritten(wct_bytes, _manifest_json(wct_bytes)))


STRUCTURAL = [
    "mask all ones, rank 0x7fffffff",
    "ranks shifted by 3",
    "base end 10**12",
    "base end -100",
    "coeffs0 ranges out of order",
    "children range past its level",
]


@pytest.mark.parametrize("label", STRUCTURAL)
def test_inconsistent_tree_structure_is_refused(tmp_path, wct_bytes, label):
    """D7: child words and level ranges that disagree with the manifest are refused on
    open (one line), and ``wavetex decode`` says so in one line with exit status 2."""
    raw = _structural_corruptions(wct_bytes)[label]
    path = tmp_path / "bad.wct"
    path.write_bytes(raw)
    with pytest.raises(ContainerError) as info:
        Container.open(path)
    assert "\n" not in str(info.value)
    cmd = [sys.executable, "-m", "wavetex.encoder", "decode", str(path), "-o", "out.npy"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST")}
    run = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=120, env=env)
    assert run.returncode == 2, run.stderr
    assert "Traceback" not in run.stderr and len(run.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out.npy").exists()


def test_crafted_numbers_and_sizes_are_refused(wct_bytes):
    """NaN or infinite scales, stats or transform scale, an ``extra`` past its bound and a
    header declaring a manifest past MAX_MANIFEST_BYTES are refused with one line."""
    from wavetex.encoder.container import MAX_EXTRA_BYTES, MAX_MANIFEST_BYTES

    manifest = _manifest_json(wct_bytes)
    scales = [list(row) for row in manifest["scales"]]
    scales[-1][0] = float("nan")
    for change, where in [
        ({"scales": scales}, "scales"),
        ({"stats": {**manifest["stats"], "psnr": float("inf")}}, "psnr"),
        ({"transform": {"type": "asinh", "scale": float("nan")}}, "transform"),
        ({"extra": {"a": [1.0, float("-inf")]}}, "extra"),
    ]:
        with pytest.raises(ContainerError, match=f"NaN or infinity at manifest.*{where}") as e:
            parse_manifest({**manifest, **change})
        assert "\n" not in str(e.value)
    with pytest.raises(ContainerError, match="extra is .* bytes, more than"):
        parse_manifest({**manifest, "extra": {"x": "y" * MAX_EXTRA_BYTES}})
    assert parse_manifest({**manifest, "extra": {"x": "y" * 1000}}).extra["x"] == "y" * 1000
    raw = bytearray(wct_bytes)
    struct.pack_into("<Q", raw, 24, MAX_MANIFEST_BYTES + 1)
    big = bytes(raw) + b"\0" * (MAX_MANIFEST_BYTES + 1)
    with pytest.raises(ContainerError, match="more than"):
        Container.from_buffer(big)
