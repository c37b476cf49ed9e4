"""Google's spherical video metadata in MP4 files: read V1 (XML) and V2 (``st3d`` / ``sv3d``), write V2.

V2 boxes live inside the video track's sample entry (``moov/trak/mdia/minf/stbl/stsd/avc1``),
as Google's spatial-media injector writes them:

- ``st3d``: full box + 1 byte stereo mode (0 mono, 1 top-bottom, 2 left-right, 3 stereo-custom, 4 right-left);
- ``sv3d`` > ``svhd`` (source name) + ``proj`` > ``prhd`` (yaw, pitch, roll, 16.16 degrees) and one of
  ``equi`` (bounds top, bottom, left, right as 0.32 fractions of the frame cropped away),
  ``cbmp`` (cube map) or ``mshp`` (mesh, e.g. YouTube's VR180 fisheye; ``ytmp`` is its early
  name, still in ExoPlayer's test data). Any other projection box is reported by its name.

V1 (the injector's default) is RDF/XML in a ``uuid`` box (ffcc8263-f855-4a93-8814-587a02521fdd)
of the video ``trak``: ``Spherical``, ``ProjectionType``, ``StereoMode`` and the crop
(``CroppedAreaImageWidthPixels`` ... ``FullPanoHeightPixels``, per eye), read into the same
fields. Where a file has both, V2 wins and a contradiction is named in ``conflict``.

FFmpeg's mov muxer drops them on re-encode unless run at ``-strict unofficial``; PyAV cannot
set stream side data, so ``inject`` rewrites the box tree of a finished file instead.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

from ..workspace import atomic_write_bytes
from . import stereo_modes

CONTAINERS = {b"moov", b"trak", b"mdia", b"minf", b"stbl", b"sv3d", b"proj", b"edts", b"udta", b"dinf"}
VISUAL_ENTRIES = {b"avc1", b"avc3", b"hvc1", b"hev1", b"vp09", b"av01", b"mp4v"}
STEREO_MODES = stereo_modes.ST3D  # st3d byte -> layout
V1_UUID = bytes.fromhex("ffcc8263f8554a938814587a02521fdd")
MAX_XML = 64 << 10  # a V1 document is a few hundred bytes


@dataclass(frozen=True)
class SphericalInfo:
    stereo: str | None  # 'mono', 'tb', 'sbs', 'rl', or None when there is no st3d box
    projection: str | None  # 'equirect', 'cubemap', 'mesh', or None when there is no sv3d box
    bounds: tuple[float, float, float, float] | None  # equirect crop (top, bottom, left, right), fractions
    yaw_pitch_roll: tuple[float, float, float] | None = None
    private: bytes = b""  # the projection box's payload (for a mesh: the mshp bytes, see video/mesh.py)
    version: str = ""  # "v2", "v1", "v1+v2" or "" without metadata
    conflict: str | None = None  # what V1 says that V2 contradicts (V2 wins)
    error: str | None = None  # metadata present but unusable (e.g. a V1 crop outside its panorama)

    @property
    def hfov_deg(self) -> float | None:
        """Horizontal field of view of the full frame's projection, from the equirect bounds."""
        if self.bounds is None:
            return None
        return 360.0 * (1.0 - self.bounds[2] - self.bounds[3])

    @property
    def vfov_deg(self) -> float | None:
        if self.bounds is None:
            return None
        return 180.0 * (1.0 - self.bounds[0] - self.bounds[1])


def _boxes(buf: bytes, off: int, end: int):
    """Yield (type, start, header_size, size) of the boxes in buf[off:end]."""
    while off + 8 <= end:
        size, typ = struct.unpack(">I4s", buf[off:off + 8])
        hdr = 8
        if size == 1:
            if off + 16 > end:
                return
            size = struct.unpack(">Q", buf[off + 8:off + 16])[0]
            hdr = 16
        elif size == 0:
            size = end - off
        if size < hdr or off + size > end:
            return  # truncated or corrupt: stop, never read past the end
        yield typ, off, hdr, size
        off += size


def _children_start(typ: bytes, off: int, hdr: int) -> int | None:
    if typ in CONTAINERS:
        return off + hdr
    if typ == b"stsd":
        return off + hdr + 8  # version/flags + entry count
    if typ in VISUAL_ENTRIES:
        return off + hdr + 78  # VisualSampleEntry fields
    return None


def _find_video_entry(buf: bytes) -> list[tuple[bytes, int, int, int]] | None:
    """Path of boxes from the top level down to the first video sample entry."""
    def walk(off: int, end: int, path: list) -> list | None:
        for typ, start, hdr, size in _boxes(buf, off, end):
            here = path + [(typ, start, hdr, size)]
            if typ == b"hdlr" and buf[start + hdr + 8:start + hdr + 12] != b"vide":
                return None  # not a video track
            if typ in VISUAL_ENTRIES:
                return here
            child = _children_start(typ, start, hdr)
            if child is not None:
                found = walk(child, start + size, here)
                if found:
                    return found
        return None
    # look into each trak separately so an audio track's handler does not stop the search
    for typ, start, hdr, size in _boxes(buf, 0, len(buf)):
        if typ == b"moov":
            for t2, s2, h2, z2 in _boxes(buf, start + hdr, start + size):
                if t2 == b"trak":
                    found = walk(s2 + h2, s2 + z2, [(typ, start, hdr, size), (t2, s2, h2, z2)])
                    if found:
                        return found
    return None


def _moov_bytes(path: Path) -> bytes:
    """The top-level moov box alone, found by seeking (media files can be many GB)."""
    with open(path, "rb") as f:
        f.seek(0, 2)
        end = f.tell()
        off = 0
        while off + 8 <= end:
            f.seek(off)
            head = f.read(16)
            size, typ = struct.unpack(">I4s", head[:8])
            if size == 1 and len(head) == 16:
                size = struct.unpack(">Q", head[8:16])[0]
            elif size == 0:
                size = end - off
            if size < 8 or off + size > end:
                return b""
            if typ == b"moov":
                f.seek(off)
                return f.read(size)
            off += size
    return b""


def _v2(data: bytes, entry) -> dict:
    """st3d/sv3d of the video sample entry ``entry`` (empty: none)."""
    out: dict = {}
    typ, start, hdr, size = entry[-1]
    for t, s, h, z in _boxes(data, start + hdr + 78, start + size):
        if t == b"st3d" and z >= h + 5:
            out["stereo"] = STEREO_MODES.get(data[s + h + 4], f"unknown({data[s + h + 4]})")
        elif t == b"sv3d":
            out["projection"] = None
            seen = []
            for t2, s2, h2, z2 in _boxes(data, s + h, s + z):
                seen.append(t2)
                if t2 != b"proj":
                    continue
                for t3, s3, h3, z3 in _boxes(data, s2 + h2, s2 + z2):
                    body = data[s3 + h3 + 4:s3 + z3]
                    seen.append(t3)
                    if t3 == b"prhd" and len(body) >= 12:
                        out["yaw_pitch_roll"] = tuple(v / 65536.0 for v in struct.unpack(">iii", body[:12]))
                    elif t3 == b"equi" and len(body) >= 16:
                        out["projection"] = "equirect"
                        out["bounds"] = tuple(v / 2**32 for v in struct.unpack(">IIII", body[:16]))
                    elif t3 == b"cbmp":
                        out["projection"] = "cubemap"
                    elif t3 in (b"mshp", b"ytmp"):  # ytmp: the early name of mshp
                        out["projection"] = "mesh"
                        out["private"] = bytes(data[s3 + h3:s3 + z3])
            if out["projection"] is None:
                names = ", ".join(repr(b.decode("latin-1")) for b in seen if b not in (b"svhd", b"proj", b"prhd"))
                out["projection"] = f"unknown(sv3d holds {names or 'no projection box'})"
    return out


def _v1(data: bytes, trak: tuple) -> dict:
    """The V1 XML of a video ``trak`` read into V2's fields (empty: none)."""
    _, start, hdr, size = trak
    for t, s, h, z in _boxes(data, start + hdr, start + size):
        if t == b"uuid" and data[s + h:s + h + 16] == V1_UUID:
            return parse_v1_xml(data[s + h + 16:s + z])
    return {}


def parse_v1_xml(xml: bytes) -> dict:
    """{stereo, projection, bounds, spherical, error} of a V1 RDF document (``GSpherical:`` tags)."""
    import xml.etree.ElementTree as ET

    if len(xml) > MAX_XML or b"<!DOCTYPE" in xml or b"<!ENTITY" in xml:
        return {"projection": "unknown(V1 XML)",
                "error": f"V1 XML of {len(xml)} bytes with a DOCTYPE/ENTITY or over {MAX_XML} bytes: not read"}
    try:
        root = ET.fromstring(xml.rstrip(b"\0"))
    except ET.ParseError as e:
        return {"projection": "unknown(V1 XML)", "error": f"V1 XML does not parse ({e})"}
    tags = {el.tag.rsplit("}", 1)[-1]: (el.text or "").strip() for el in root.iter()}
    out: dict = {"spherical": tags.get("Spherical", "").lower() == "true"}
    if "StereoMode" in tags:
        out["stereo"] = stereo_modes.V1.get(tags["StereoMode"].lower(), f"unknown({tags['StereoMode']})")
    proj = tags.get("ProjectionType", "equirectangular").lower()
    out["projection"] = "equirect" if proj == "equirectangular" else f"unknown(V1 {proj})"
    if not out["spherical"]:
        out["projection"] = "flat"
    crop = ("CroppedAreaImageWidthPixels", "CroppedAreaImageHeightPixels", "FullPanoWidthPixels",
            "FullPanoHeightPixels", "CroppedAreaLeftPixels", "CroppedAreaTopPixels")
    if any(k in tags for k in crop[:4]):
        try:
            w, h, fw, fh = (int(tags[k]) for k in crop[:4])
            left, top = int(tags.get(crop[4], 0)), int(tags.get(crop[5], 0))
        except (KeyError, ValueError):
            out["error"] = "V1 crop incomplete or not integers (needs the width, height and full panorama size)"
            return out
        if not (0 < w <= fw and 0 < h <= fh and 0 <= left <= fw - w and 0 <= top <= fh - h):
            out["error"] = (f"V1 crop {w}x{h} at ({left}, {top}) does not fit its {fw}x{fh} panorama: "
                            "fix the CroppedArea*/FullPano* values")
            return out
        out["bounds"] = (top / fh, (fh - top - h) / fh, left / fw, (fw - left - w) / fw)
    elif out["projection"] == "equirect":
        out["bounds"] = (0.0, 0.0, 0.0, 0.0)  # no crop: each eye is the full 360 x 180 panorama (the RFC's default)
    return out


def _conflict(v1: dict, v2: dict) -> str | None:
    said = []
    for key in ("stereo", "projection"):
        if v1.get(key) and v2.get(key) and v1[key] != v2[key]:
            said.append(f"{key} {v1[key]} (V1) vs {v2[key]} (V2)")
    b1, b2 = v1.get("bounds"), v2.get("bounds")
    if b1 and b2 and max(abs(a - b) for a, b in zip(b1, b2)) > 1e-3:
        said.append(f"crop bounds {tuple(round(b, 4) for b in b1)} (V1) vs {tuple(round(b, 4) for b in b2)} (V2)")
    return "; ".join(said) or None


def read(path: str | Path) -> SphericalInfo:
    """Spherical metadata of an MP4/MOV file (all None for other files or none present)."""
    data = _moov_bytes(Path(path))
    entry = _find_video_entry(data)
    if not entry:
        return SphericalInfo(None, None, None)
    v2, v1 = _v2(data, entry), _v1(data, entry[1])
    if not v2 and not v1:
        return SphericalInfo(None, None, None)
    got = {**v1, **v2}  # V2 wins; V1 fills what V2 leaves out
    if v2.get("projection"):
        got["bounds"], got["error"] = v2.get("bounds"), None
    version = "v1+v2" if v1 and v2 else "v2" if v2 else "v1"
    return SphericalInfo(got.get("stereo"), got.get("projection"), got.get("bounds"), got.get("yaw_pitch_roll"),
                         got.get("private", b""), version, _conflict(v1, v2) if v1 and v2 else None,
                         got.get("error"))


def _full_box(typ: bytes, body: bytes) -> bytes:
    return struct.pack(">I4s", 8 + 4 + len(body), typ) + b"\0\0\0\0" + body


def _box(typ: bytes, body: bytes) -> bytes:
    return struct.pack(">I4s", 8 + len(body), typ) + body


def equi_payload(bounds: tuple[float, float, float, float]) -> bytes:
    """An ``equi`` box's payload (FullBox version/flags and the 0.32 crop bounds)."""
    return b"\0\0\0\0" + struct.pack(">IIII", *(min(int(round(b * 2**32)), 2**32 - 1) for b in bounds))


def build_boxes(stereo: str, bounds: tuple[float, float, float, float] | None = None, mesh: bytes = b"",
                yaw_pitch_roll: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> bytes:
    """st3d + sv3d boxes as Google's injector writes them: an ``equi`` projection with ``bounds``,
    or an ``mshp`` one with the payload ``mesh`` (video/mesh.py ``encode_mshp``)."""
    mode = stereo_modes.ST3D_CODE[stereo]
    st3d = _full_box(b"st3d", bytes([mode]))
    svhd = _full_box(b"svhd", b"StereoUrban synthetic renderer\0")
    prhd = _full_box(b"prhd", struct.pack(">iii", *(int(round(v * 65536)) for v in yaw_pitch_roll)))
    data = _box(b"mshp", mesh) if mesh else _box(b"equi", equi_payload(bounds or (0.0, 0.0, 0.0, 0.0)))
    return st3d + _box(b"sv3d", svhd + _box(b"proj", prhd + data))


def inject(path: str | Path, stereo: str, bounds: tuple[float, float, float, float] | None = None,
           mesh: bytes = b"", yaw_pitch_roll: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
    """Add st3d/sv3d (see ``build_boxes``) to the video sample entry of an MP4 in place (atomically).

    Box sizes on the path up are grown; chunk offsets (stco/co64) are shifted when moov
    precedes mdat.
    """
    inject_boxes(path, build_boxes(stereo, bounds, mesh, yaw_pitch_roll))


def inject_boxes(path: str | Path, extra: bytes) -> None:
    """Append the boxes ``extra`` to the video sample entry of an MP4 in place (see ``inject``)."""
    path = Path(path)
    data = bytearray(path.read_bytes())
    entry = _find_video_entry(bytes(data))
    if entry is None:
        raise ValueError(f"{path}: no video sample entry to carry spherical metadata")
    typ, start, hdr, size = entry[-1]
    insert_at = start + size
    for _, s, h, z in entry:
        if h != 8:
            raise ValueError(f"{path}: 64-bit box sizes on the metadata path are not supported")
        struct.pack_into(">I", data, s, z + len(extra))
    moov_start = entry[0][1]
    data[insert_at:insert_at] = extra
    # if media data follows the moov box, every chunk offset moved by len(extra)
    mdat_after = any(t == b"mdat" and s > moov_start for t, s, h, z in _boxes(bytes(data), 0, len(data)))
    if mdat_after:
        _shift_chunk_offsets(data, moov_start, len(extra))
    atomic_write_bytes(path, bytes(data))


def _shift_chunk_offsets(data: bytearray, moov_start: int, delta: int) -> None:
    buf = bytes(data)

    def walk(off: int, end: int) -> None:
        for typ, s, h, z in _boxes(buf, off, end):
            if typ == b"stco":
                n = struct.unpack(">I", buf[s + h + 4:s + h + 8])[0]
                for i in range(n):
                    p = s + h + 8 + 4 * i
                    struct.pack_into(">I", data, p, struct.unpack(">I", buf[p:p + 4])[0] + delta)
            elif typ == b"co64":
                n = struct.unpack(">I", buf[s + h + 4:s + h + 8])[0]
                for i in range(n):
                    p = s + h + 8 + 8 * i
                    struct.pack_into(">Q", data, p, struct.unpack(">Q", buf[p:p + 8])[0] + delta)
            elif typ in CONTAINERS:
                walk(s + h, s + z)

    for typ, s, h, z in _boxes(buf, 0, len(buf)):
        if typ == b"moov" and s == moov_start:
            walk(s + h, s + z)
