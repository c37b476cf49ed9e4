import sqlite3
import subprocess
import sys
import textwrap
import time

import pytest

from stereourban.ledger import Ledger


def test_record_get_attempts_history(tmp_path):
    with Ledger(tmp_path / "l.sqlite") as led:
        assert led.status("probe", "a") == "pending"
        led.record("probe", "a", "a", "video", "failed", "boom", {"x": 1})
        led.record("probe", "a", "a", "video", "done", "", {"layout": "sbs"}, seconds=1.5)
        e = led.get("probe", "a")
        assert (e.status, e.attempts, e.figures, e.seconds) == ("done", 2, {"layout": "sbs"}, 1.5)
        assert led.history("probe", "a") == [("failed", "boom"), ("done", "")]
        led.record("rectify", "a-c000", "a", "clip", "filtered", "too dark")
        assert [x.item for x in led.entries(video_id="a")] == ["a", "a-c000"]
        with pytest.raises(ValueError):
            led.record("probe", "b", "b", "video", "maybe")
        led.forget("probe", "a")
        assert led.get("probe", "a") is None


def test_kill_9_mid_writes_leaves_only_complete_rows(tmp_path):
    db = tmp_path / "l.sqlite"
    code = textwrap.dedent(f"""
        from stereourban.ledger import Ledger
        led = Ledger({str(db)!r})
        i = 0
        while True:
            led.record("s", f"item{{i}}", "v", "video", "done", "", {{"payload": "x" * 5000, "i": i}})
            i += 1
    """)
    proc = subprocess.Popen([sys.executable, "-c", code])
    time.sleep(1.5)
    proc.kill()
    proc.wait()
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    con.close()
    with Ledger(db) as led:
        entries = led.entries("s")
        assert len(entries) > 5
        for e in entries:  # every row that exists is whole
            assert e.figures["payload"] == "x" * 5000 and e.item == f"item{e.figures['i']}"
        assert len(led.entries("s")) == len({e.item for e in entries})
