"""The manifest builder on info dicts shaped exactly as yt-dlp returns them (no network)."""

from stereourban.discover import select, vr180_evidence
from stereourban.manifest import Source, load_manifest, write_manifest


def yt_info(vid, title, formats, description="", license=None):
    # the keys yt-dlp's YouTube extractor returns (process=False), trimmed to what matters
    return {"id": vid, "title": title, "description": description, "uploader": "Walker", "channel": "Walker",
            "duration": 1834, "license": license, "extractor": "youtube", "extractor_key": "Youtube",
            "webpage_url": f"https://www.youtube.com/watch?v={vid}", "original_url": f"https://www.youtube.com/watch?v={vid}",
            "formats": formats, "_type": "video"}


def f(fid, note, vcodec="avc1.640033", height=2160):
    return {"format_id": fid, "format_note": note, "vcodec": vcodec, "acodec": "none", "height": height,
            "ext": "mp4", "protocol": "https", "format": f"{fid} - {height}x{height} ({note})"}


VR = yt_info("aB3dEf9hIjK", "Tokyo night walk", [f("315", "2160s, mesh"), f("137", "1080p", height=1080)],
             "Shibuya crossing\nrecorded with a Canon dual fisheye", "Creative Commons Attribution license (reuse allowed)")
FLAT = yt_info("zz1", "Tokyo night walk 4K", [f("401", "2160p"), f("140", "medium", vcodec="none")])
TITLED = yt_info("vr2", "Madrid walking tour VR180 3D", [f("401", "2160p")])


def test_vr180_evidence_from_formats_or_title():
    assert "2160s, mesh" in vr180_evidence(VR)
    assert vr180_evidence(FLAT) is None
    assert "VR180" in vr180_evidence(TITLED)
    assert "projection" in vr180_evidence({**FLAT, "projection": "equirectangular"})


def test_select_builds_manifest_rows_and_says_why_others_were_skipped():
    kept, skipped = select([VR, FLAT, TITLED])
    assert [s.video_id for s in kept] == ["youtube-ab3def9hijk", "youtube-vr2"]
    a = kept[0]
    assert a.url == "https://www.youtube.com/watch?v=aB3dEf9hIjK" and a.title == "Tokyo night walk"
    assert a.caption == "Shibuya crossing" and a.license.startswith("Creative Commons")
    assert skipped == [("youtube-zz1", "no sign of VR180 (formats, projection, title)")]


def test_merging_skips_known_ids_and_urls(tmp_path):
    out = tmp_path / "m.csv"
    write_manifest(out, [Source("mine", "https://www.youtube.com/watch?v=vr2")])
    known = load_manifest(out)
    kept, skipped = select([VR, TITLED], known)
    assert [s.video_id for s in kept] == ["youtube-ab3def9hijk"]
    assert ("youtube-vr2", "already in the manifest") in skipped
    write_manifest(out, known + kept)
    assert [s.video_id for s in load_manifest(out)] == ["mine", "youtube-ab3def9hijk"]
