"""The duckdb store: schema, migrations, transactions, locking."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import duckdb
import pytest

from backend.errors import MapreviewError
from backend.migrations import LATEST, MIGRATIONS, Migration
from backend.store import Store, utcnow

TABLES = {"schema_migrations", "sites", "versions", "frames", "runs", "detections", "annotations", "reviews",
          "reconstructions", "sparse_points", "point_tracks", "depth_maps", "maps", "comparisons", "change_objects", "artifacts"}


def _tables(path) -> set[str]:
    con = duckdb.connect(str(path), read_only=True)
    try:
        return {r[0] for r in con.execute("SELECT table_name FROM information_schema.tables").fetchall()}
    finally:
        con.close()


def test_new_store_gets_the_latest_schema(tmp_path):
    store = Store(tmp_path / "maps.duckdb")
    assert store.schema_version() == 0
    assert store.migrate() == LATEST
    assert store.schema_version() == LATEST
    assert _tables(store.path) == TABLES
    with store.reader() as con:
        cols = {r[0] for r in con.execute("SELECT column_name FROM information_schema.columns "
                                          "WHERE table_name = 'frames'").fetchall()}
    assert {"idx", "timestamp_s", "image_path", "width", "height", "registered", "cam_from_world",
            "camera_params"} <= cols


def test_migration_keeps_data_and_is_applied_once(tmp_path):
    path = tmp_path / "maps.duckdb"
    old = Store(path)
    with old.transaction() as con:
        old.ensure_version(con, "lobby", "v1", source="/drive", source_kind="images")
    extra = Migration(LATEST + 1, "test: site notes", ("ALTER TABLE sites ADD COLUMN notes VARCHAR",))
    new = Store(path, migrations=(*MIGRATIONS, extra))
    assert new.migrate() == LATEST + 1
    assert Store(path, migrations=(*MIGRATIONS, extra)).migrate() == LATEST + 1  # nothing left to apply
    with new.reader() as con:
        assert con.execute("SELECT name, notes FROM sites").fetchall() == [("lobby", None)]
        assert [r[0] for r in con.execute("SELECT version FROM schema_migrations ORDER BY 1").fetchall()] == \
            list(range(1, LATEST + 2))


def test_release_1_store_migrates_with_its_frames(tmp_path):
    path = tmp_path / "maps.duckdb"
    v1 = Store(path, migrations=MIGRATIONS[:1])
    with v1.transaction() as con:
        vid = v1.ensure_version(con, "lobby", "v1", source="/drive", source_kind="images")
        con.execute("INSERT INTO frames (version_id, idx, image_path, source_name, width, height, sharpness) "
                    "VALUES (?, 0, 'frames-x/000000.png', 'a.png', 640, 480, 12.5)", [vid])
    assert Store(path).migrate() == LATEST
    with Store(path).reader() as con:
        assert con.execute("SELECT idx, source_name, sharpness, reproj_error_px, num_points FROM frames").fetchall() \
            == [(0, "a.png", 12.5, None, None)]


def test_failed_migration_is_rolled_back(tmp_path):
    path = tmp_path / "maps.duckdb"
    Store(path).migrate()
    broken = Migration(LATEST + 1, "broken", ("ALTER TABLE sites ADD COLUMN notes VARCHAR", "SELECT * FROM nowhere"))
    with pytest.raises(MapreviewError, match=rf"migration {LATEST + 1} \(broken\) failed"):
        Store(path, migrations=(*MIGRATIONS, broken)).migrate()
    assert Store(path).schema_version() == LATEST
    con = duckdb.connect(str(path), read_only=True)
    assert "notes" not in {r[0] for r in con.execute("DESCRIBE sites").fetchall()}
    con.close()


def test_store_from_a_newer_mapreview_is_refused(tmp_path):
    path = tmp_path / "maps.duckdb"
    future = Migration(LATEST + 1, "future", ("CREATE TABLE future (x INTEGER)",))
    Store(path, migrations=(*MIGRATIONS, future)).migrate()
    with pytest.raises(MapreviewError, match=r"newer mapreview"):
        Store(path).migrate()


def test_not_a_store_gives_a_clear_error(tmp_path):
    path = tmp_path / "maps.duckdb"
    path.write_bytes(b"this is not a database" * 100)
    with pytest.raises(MapreviewError, match=str(path)):
        Store(path).migrate()


def test_transaction_rolls_back_on_error(tmp_path):
    store = Store(tmp_path / "maps.duckdb")
    with pytest.raises(RuntimeError):
        with store.transaction() as con:
            store.ensure_version(con, "lobby", "v1", source="/drive", source_kind="images")
            raise RuntimeError("stage crashed")
    with store.reader() as con:
        assert con.execute("SELECT count(*) FROM sites").fetchone()[0] == 0
        assert store.version_id(con, "lobby", "v1") is None
        with pytest.raises(MapreviewError, match="no version lobby/v1"):
            store.require_version(con, "lobby", "v1")


def test_check_constraints_reject_bad_values(tmp_path):
    store = Store(tmp_path / "maps.duckdb")
    with pytest.raises(duckdb.ConstraintException):
        with store.transaction() as con:
            con.execute("INSERT INTO reviews (version_id, frame_idx, verdict, author, created_at) "
                        "VALUES (1, 0, 'maybe', 'ann', ?)", [utcnow()])


def test_waits_for_another_process_then_names_it(tmp_path):
    path = tmp_path / "maps.duckdb"
    Store(path).migrate()
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import duckdb, sys, time
        con = duckdb.connect({str(path)!r})
        print("locked", flush=True)
        time.sleep(float(sys.argv[1]))
        con.close()
        """), "1.0"], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        # Short wait: refused with a message naming the holder ...
        with pytest.raises(MapreviewError, match="in use by another process"):
            with Store(path, lock_timeout_s=0.2).reader():
                pass
        # ... a longer one succeeds once the other process lets go.
        with Store(path, lock_timeout_s=10).transaction() as con:
            con.execute("SELECT 1")
    finally:
        holder.wait(timeout=10)


def test_paths_read_from_the_store_stay_inside_their_folder(tmp_path):
    from backend.workspace import inside

    assert inside(tmp_path, "frames/frame-3.png") == tmp_path / "frames" / "frame-3.png"
    assert inside(tmp_path, "perceive/../frames/a.png") == tmp_path / "frames" / "a.png"
    for bad in ("../other/maps.duckdb", "/etc/passwd", "frames/../../x", "..\\x"):
        with pytest.raises(MapreviewError, match="leads out of"):
            inside(tmp_path, bad)
