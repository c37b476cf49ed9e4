import json

import pytest

from stereourban.manifest import ManifestError, Source, load_manifest, write_manifest


def write(tmp_path, text, name="m.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_csv_with_optional_columns_and_relative_paths(tmp_path):
    p = write(tmp_path, "video_id,url,title,start_s,end_s,baseline_m,layout\n"
                        "walk-01,videos/a.mp4,A walk,5,65,0.064,sbs\n"
                        "yt_02,https://www.youtube.com/watch?v=abc,,,,,\n")
    a, b = load_manifest(p)
    assert a.video_id == "walk-01" and a.url == str((tmp_path / "videos/a.mp4").resolve())
    assert (a.start_s, a.end_s, a.baseline_m, a.layout) == (5.0, 65.0, 0.064, "sbs")
    assert a.local_path == tmp_path / "videos/a.mp4"
    assert b.local_path is None and b.start_s is None and b.layout is None


def test_jsonl(tmp_path):
    p = write(tmp_path, json.dumps({"video_id": "v1", "url": "file:///x/y.mp4", "caption": "hi"}) + "\n\n", "m.jsonl")
    (s,) = load_manifest(p)
    assert s.caption == "hi" and str(s.local_path) == "/x/y.mp4"


@pytest.mark.parametrize("vid", ["../etc", "a/b", "a\\b", "", "x" * 65, "bad id", ".."])
def test_unsafe_video_ids_are_rejected_with_the_line(tmp_path, vid):
    p = write(tmp_path, f"video_id,url\nok,a.mp4\n\"{vid}\",b.mp4\n")
    with pytest.raises(ManifestError, match=r"m.csv:3: video_id"):
        load_manifest(p)


def test_missing_column_duplicate_and_bad_values(tmp_path):
    with pytest.raises(ManifestError, match="missing required column.*url"):
        load_manifest(write(tmp_path, "video_id,title\na,b\n"))
    with pytest.raises(ManifestError, match=r"m.csv:3: duplicate video_id 'a' \(first on line 2\)"):
        load_manifest(write(tmp_path, "video_id,url\na,x.mp4\na,y.mp4\n"))
    with pytest.raises(ManifestError, match=r"m.csv:2: layout 'side' is not one of"):
        load_manifest(write(tmp_path, "video_id,url,layout\na,x.mp4,side\n"))
    with pytest.raises(ManifestError, match=r"m.csv:2: column 'start_s' must be a number"):
        load_manifest(write(tmp_path, "video_id,url,start_s\na,x.mp4,soon\n"))
    with pytest.raises(ManifestError, match="end_s .* must be after start_s"):
        load_manifest(write(tmp_path, "video_id,url,start_s,end_s\na,x.mp4,10,5\n"))
    with pytest.raises(ManifestError, match="empty url"):
        load_manifest(write(tmp_path, "video_id,url\na,\n"))
    with pytest.raises(ManifestError, match="no rows"):
        load_manifest(write(tmp_path, "video_id,url\n"))


def test_unreadable_manifest(tmp_path):
    with pytest.raises(ManifestError, match="manifest not found"):
        load_manifest(tmp_path / "missing.csv")
    (tmp_path / "dir.csv").mkdir()
    with pytest.raises(ManifestError, match="cannot read manifest"):
        load_manifest(tmp_path / "dir.csv")
    with pytest.raises(ManifestError, match=r"m.jsonl:1: not valid JSON"):
        load_manifest(write(tmp_path, "{nope\n", "m.jsonl"))


def test_write_then_read_round_trip(tmp_path):
    src = [Source("a", str(tmp_path / "a.mp4"), title="T, with comma", start_s=1.5, layout="tb")]
    write_manifest(tmp_path / "out.csv", src)
    assert load_manifest(tmp_path / "out.csv") == src
    assert Source.from_row(src[0].to_row()) == src[0]
